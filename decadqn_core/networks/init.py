"""The project's one orthogonal initializer, without LAPACK.

flax's `nn.initializers.orthogonal` takes the Q of a QR decomposition, a LAPACK call
(`lapack_sgeqrf_ffi`) on XLA's CPU backend. Under a vmap (independent agents, vmapped seeds,
QPLEX's kernels) that call is batched, and jaxlib runs the batch through `ParallelBatchMap`
on the intra-op pool that the same program's threads already hold: on a 2-core machine every
thread waits in `BlockingCounter::Wait` and the program never returns (docs/algorithms.md,
"Known limits"). Gram-Schmidt in plain XLA ops (matmuls, reductions, a loop) draws the same
matrix without any custom call, batched or not.

Distribution: the columns of a Gaussian matrix orthonormalised in order are the Q of its QR
decomposition with a positive diagonal in R, which is Haar-distributed on the orthogonal
group (or the Stiefel manifold for a rectangular one), as flax's Q with its sign fix is.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# Columns orthonormalised together: the projections onto earlier blocks are matmuls, and
# only the few columns inside a block go one at a time.
_BLOCK = 32


def _orthonormalise_block(v):
    """Gram-Schmidt of the columns of v [m, b] among themselves, each projection done twice
    (once loses orthogonality in float32)."""
    idx = jnp.arange(v.shape[1])

    def column(j, q):
        x = v[:, j]
        for _ in range(2):
            x = x - q @ ((q.T @ x) * (idx < j))
        return q.at[:, j].set(x / jnp.linalg.norm(x))

    return jax.lax.fori_loop(0, v.shape[1], column, jnp.zeros_like(v))


def orthonormal_columns(a):
    """Q of the QR decomposition of a [m, n] (m >= n) with a positive diagonal in R, by block
    classical Gram-Schmidt run twice per block (BCGS2: project out the earlier blocks, then
    orthonormalise within the block; again): the second round removes what the first lost
    to rounding, where one round left 64 x 64 kernels orthogonal to only 2e-4. Plain XLA ops."""
    m, n = a.shape
    if m < n:
        raise ValueError(f"orthonormal_columns: needs rows >= columns, got {a.shape}")
    blocks = []
    for start in range(0, n, _BLOCK):
        v = a[:, start:start + _BLOCK]
        q = jnp.concatenate(blocks, 1) if blocks else None
        for _ in range(2):
            if q is not None:
                v = v - q @ (q.T @ v)
            v = _orthonormalise_block(v)
        blocks.append(v)
    return jnp.concatenate(blocks, 1)


def orthogonal(scale: float = 1.0, column_axis: int = -1):
    """Drop-in for `nn.initializers.orthogonal(scale, column_axis)`: the same shapes and
    distribution, no LAPACK call (module docstring)."""

    def init(key, shape, dtype=jnp.float32):
        if len(shape) < 2:
            raise ValueError(f"orthogonal: needs at least a 2-D shape, got {shape}")
        cols = shape[column_axis]
        rows = math.prod(shape) // cols
        a = jax.random.normal(key, (max(rows, cols), min(rows, cols)), jnp.float32)
        q = orthonormal_columns(a)
        if rows < cols:
            q = q.T
        q = jnp.moveaxis(q.reshape(tuple(s for i, s in enumerate(shape) if i != column_axis % len(shape)) + (cols,)),
                         -1, column_axis)
        return (scale * q).astype(dtype)

    return init
