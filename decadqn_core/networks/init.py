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


def orthonormal_columns(a):
    """Q of the QR decomposition of a [m, n] (m >= n) with a positive diagonal in R, by
    classical Gram-Schmidt with every projection done twice (CGS2: "twice is enough", where
    one pass left 64 x 64 kernels orthogonal to only 2e-4 in float32). Plain XLA ops, and one
    loop over the columns: the compile time of a run's init program is mostly these loops
    (SMAX 3m Dec-ADQN at full optimisation: 10.4 s with a block version of four or more
    loops per matrix, 4.1 s with one), and it is paid by every process that starts a run."""
    m, n = a.shape
    if m < n:
        raise ValueError(f"orthonormal_columns: needs rows >= columns, got {a.shape}")
    idx = jnp.arange(n)

    def column(j, q):
        x = a[:, j]
        for _ in range(2):
            x = x - q @ ((q.T @ x) * (idx < j))
        return q.at[:, j].set(x / jnp.linalg.norm(x))

    return jax.lax.fori_loop(0, n, column, jnp.zeros_like(a))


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
