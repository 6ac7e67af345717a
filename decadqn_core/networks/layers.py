"""Building blocks shared by the agent network and the critic."""
from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from decadqn_core.networks.init import orthogonal


class ImageEmbedder(nn.Module):
    """Two 3x3 convolutions then one Dense layer, over any number of leading axes.

    SAME padding keeps the grid, so the Dense layer's size follows the observation's cells.
    """

    features: int
    channels: int = 32
    dense_init: tuple | None = None  # (kernel_init, bias_init) of the Dense layer; None: flax's

    @nn.compact
    def __call__(self, x):
        lead, grid = x.shape[:-3], x.shape[-3:]
        x = x.reshape((-1, *grid)).astype(jnp.float32)
        x = nn.relu(nn.Conv(self.channels, (3, 3), padding="SAME", name="conv_0")(x))
        x = nn.relu(nn.Conv(self.channels, (3, 3), padding="SAME", name="conv_1")(x))
        x = x.reshape((x.shape[0], -1))
        init = {} if self.dense_init is None else dict(zip(("kernel_init", "bias_init"), self.dense_init))
        x = nn.relu(nn.Dense(self.features, name="dense", **init)(x))
        return x.reshape((*lead, self.features))


class VectorEmbedder(nn.Module):
    features: int
    dense_init: tuple | None = None  # (kernel_init, bias_init); None: orthogonal(1), zero bias

    @nn.compact
    def __call__(self, x):
        # Orthogonal(1) kernel, zero bias: JaxMARL's RNN Q-network.
        kernel_init, bias_init = self.dense_init or (orthogonal(1.0), nn.initializers.zeros)
        dense = nn.Dense(self.features, kernel_init=kernel_init, bias_init=bias_init, name="dense")
        return nn.relu(dense(x.astype(jnp.float32)))


def embedder(kind: str, features: int, channels: int, name: str, dense_init: tuple | None = None) -> nn.Module:
    if kind == "image":
        return ImageEmbedder(features, channels, dense_init, name=name)
    if kind == "vector":
        return VectorEmbedder(features, dense_init, name=name)
    raise ValueError(f"unknown embedder kind {kind!r}; valid choices: ['image', 'vector']")


class _DenseParams(nn.Module):
    """The parameters of one `nn.Dense` layer (same names, shapes and initializers), returned
    rather than applied, so that a GRU can fuse its gates into one matrix product."""

    in_features: int
    features: int
    use_bias: bool
    kernel_init: Callable

    @nn.compact
    def __call__(self):
        kernel = self.param("kernel", self.kernel_init, (self.in_features, self.features), jnp.float32)
        if not self.use_bias:
            return kernel, None
        return kernel, self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)


class _GRUCellParams(nn.Module):
    """`nn.GRUCell`'s parameters under its own names (ir, iz, in with bias; hr, hz; hn with
    bias), stacked per side: (input kernel [F, 3H], input bias [3H], hidden kernel [H, 3H],
    hn bias [H])."""

    in_features: int
    features: int

    @nn.compact
    def __call__(self):
        F, H = self.in_features, self.features
        lecun, orth = nn.initializers.lecun_normal(), orthogonal()
        ins = [_DenseParams(F, H, True, lecun, name=n)() for n in ("ir", "iz", "in")]
        hid = [_DenseParams(H, H, n == "hn", orth, name=n)() for n in ("hr", "hz", "hn")]
        return (jnp.concatenate([k for k, _ in ins], 1), jnp.concatenate([b for _, b in ins]),
                jnp.concatenate([k for k, _ in hid], 1), hid[2][1])


class _GRUParams(nn.Module):
    """Keeps the parameter path rnn/gru/cell/... of checkpoints written before the fused GRU."""

    in_features: int
    features: int

    @nn.compact
    def __call__(self):
        return _GRUCellParams(self.in_features, self.features, name="cell")()


def _gates(gi, gh, b_hn, h):
    """nn.GRUCell's update from the input part gi and the hidden part gh of the three gates."""
    i_r, i_z, i_n = jnp.split(gi, 3, -1)
    h_r, h_z, h_n = jnp.split(gh, 3, -1)
    r = nn.sigmoid(i_r + h_r)
    z = nn.sigmoid(i_z + h_z)
    n = jnp.tanh(i_n + r * (h_n + b_hn))
    return (1.0 - z) * n + z * h


class ResetGRU(nn.Module):
    """`nn.GRUCell` over a time-major sequence [T, B, F] whose carry resets on `first` [T, B].

    The same function and parameters as scanning the cell, arranged for XLA's CPU backend:
    each step does two products, [B, F] x [F, 3H] and [B, H] x [H, 3H], where the cell does
    six small ones. (Measured on this repository's 2-core machine, B=96, H=64: forward 12 ms
    against 14, gradient 30 ms against 36; taking the input products out of the loop as one
    [T*B, F] product was slower, 35 ms, and so was unrolling.)

    With `xs_alt`, the cell is also applied to an alternative input from the same carry, so
    that a critic can be evaluated at a counterfactual current action without disturbing the
    history built from the taken ones; it reuses the step's hidden product.
    """

    features: int

    @nn.compact
    def __call__(self, h0, xs, firsts, xs_alt=None):
        k_i, b_i, k_h, b_hn = _GRUParams(xs.shape[-1], self.features, name="gru")()

        def step(h, inp):
            x, x_alt, first = inp
            h = jnp.where(first[..., None], jnp.zeros_like(h), h)
            gh = h @ k_h
            h_next = _gates(x @ k_i + b_i, gh, b_hn, h)
            if x_alt is None:
                return h_next, h_next
            return h_next, (h_next, _gates(x_alt @ k_i + b_i, gh, b_hn, h))

        return jax.lax.scan(step, h0, (xs, xs_alt, firsts))
