"""Building blocks shared by the agent network and the critic."""
from __future__ import annotations

from collections.abc import Callable
import math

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


def _gate_parts(gi, gh, b_hn, h):
    """nn.GRUCell's update from the input part gi and the hidden part gh of the three gates,
    with what its derivative needs: (h_next, r, z, n, h_n + b_hn)."""
    i_r, i_z, i_n = jnp.split(gi, 3, -1)
    h_r, h_z, h_n = jnp.split(gh, 3, -1)
    r = nn.sigmoid(i_r + h_r)
    z = nn.sigmoid(i_z + h_z)
    hn = h_n + b_hn
    n = jnp.tanh(i_n + r * hn)
    return (1.0 - z) * n + z * h, r, z, n, hn


def _gates(gi, gh, b_hn, h):
    return _gate_parts(gi, gh, b_hn, h)[0]


def _scan(h0, xs, firsts, k_i, b_i, k_h, b_hn, keep: bool):
    """The per-step GRU loop; with `keep`, also what its derivative needs at every step."""

    def step(h, inp):
        x, first = inp
        h = jnp.where(first[..., None], jnp.zeros_like(h), h)
        h_next, r, z, n, hn = _gate_parts(x @ k_i + b_i, h @ k_h, b_hn, h)
        return h_next, ((h_next, h, r, z, n, hn) if keep else h_next)

    return jax.lax.scan(step, h0, (xs, firsts))


@jax.custom_vjp
def hoisted_gru(h0, xs, firsts, k_i, b_i, k_h, b_hn):
    """ResetGRU's loop over [T, B, F] whose gradient takes every product that does not depend
    on the recurrence out of the loop: the four weight gradients and the input gradient are
    single products over all T*B rows, where autodiff of the loop accumulates each weight
    gradient from T products [F, B] x [B, 3H], too thin to run well when B is small. Only
    the hidden product's transpose stays in the backward loop. The forward is the per-step
    loop (on this repository's 2-core machine its two products run side by side; one input
    product over all steps before it was not faster). The same function and gradient as
    autodiff of the loop, up to float summation order."""
    return _scan(h0, xs, firsts, k_i, b_i, k_h, b_hn, keep=False)


def _hoisted_fwd(h0, xs, firsts, k_i, b_i, k_h, b_hn):
    h_last, (ys, *saved) = _scan(h0, xs, firsts, k_i, b_i, k_h, b_hn, keep=True)
    return (h_last, ys), (xs, firsts, k_i, k_h, *saved)


def _hoisted_bwd(res, cts):
    xs, firsts, k_i, k_h, h_in, r, z, n, hn = res
    d_last, d_ys = cts
    k_h_t = k_h.T

    def step(dh, inp):
        dy, first, h, r, z, n, hn = inp
        d = dy + dh
        da_n = d * (1.0 - z) * (1.0 - n * n)
        d_ar = da_n * hn * r * (1.0 - r)
        d_az = d * (h - n) * z * (1.0 - z)
        d_hn = da_n * r
        dh_prev = d * z + jnp.concatenate([d_ar, d_az, d_hn], -1) @ k_h_t
        dh_prev = jnp.where(first[..., None], jnp.zeros_like(dh_prev), dh_prev)
        return dh_prev, (d_ar, d_az, da_n, d_hn)

    dh0, (d_ar, d_az, da_n, d_hn) = jax.lax.scan(step, d_last, (d_ys, firsts, h_in, r, z, n, hn), reverse=True)
    F, H = xs.shape[-1], h_in.shape[-1]
    x_rows, h_rows = xs.reshape(-1, F), h_in.reshape(-1, H)
    d_in = [g.reshape(-1, H) for g in (d_ar, d_az, da_n)]
    d_hid = [d_in[0], d_in[1], d_hn.reshape(-1, H)]
    d_xs = sum(g @ k.T for g, k in zip((d_ar, d_az, da_n), jnp.split(k_i, 3, -1)))
    d_k_i = jnp.concatenate([x_rows.T @ g for g in d_in], 1)
    d_k_h = jnp.concatenate([h_rows.T @ g for g in d_hid], 1)
    return dh0, d_xs, None, d_k_i, jnp.concatenate([g.sum(0) for g in d_in]), d_k_h, d_hid[2].sum(0)


hoisted_gru.defvjp(_hoisted_fwd, _hoisted_bwd)


def hoists(rows: int, in_features: int, mode: str) -> bool:
    """Whether ResetGRU's gradient is `hoisted_gru`'s (`network.gru_products`). "auto": where
    the batch rows are at most twice the input's width, which is where that measured faster on
    this repository's 2-core CPU machine, T=128 (`benchmarks/gru_gradient.py`, docs/benchmarks.md):
    1.41x at B=32, F=H=448 (the authors' SMAX U), 1.42x at B=96, F=H=64 (shared agents on SMAX
    3m), 2.5x at B=12, F=H=128; 0.92x at B=384, F=H=64."""
    if mode == "auto":
        return rows <= 2 * in_features
    return mode == "hoisted"


class ResetGRU(nn.Module):
    """`nn.GRUCell` over a time-major sequence [T, B, F] whose carry resets on `first` [T, B].

    The same function and parameters as scanning the cell, arranged for XLA's CPU backend:
    each step does two products, [B, F] x [F, 3H] and [B, H] x [H, 3H], where the cell does
    six small ones. (Measured on this repository's 2-core machine, B=96, H=64: forward 12 ms
    against 14, gradient 30 ms against 36.) Where `hoists` says so, its gradient takes the
    weight and input products out of the loop (`hoisted_gru`).

    With `xs_alt`, the cell is also applied to an alternative input from the same carry, so
    that a critic can be evaluated at a counterfactual current action without disturbing the
    history built from the taken ones; it reuses the step's hidden product.
    """

    features: int
    products: str = "auto"  # network.gru_products: auto | hoisted | per_step

    @nn.compact
    def __call__(self, h0, xs, firsts, xs_alt=None):
        k_i, b_i, k_h, b_hn = _GRUParams(xs.shape[-1], self.features, name="gru")()
        rows = math.prod(xs.shape[1:-1])
        if xs_alt is None and hoists(rows, xs.shape[-1], self.products):
            return hoisted_gru(h0, xs, firsts, k_i, b_i, k_h, b_hn)

        def step(h, inp):
            x, x_alt, first = inp
            h = jnp.where(first[..., None], jnp.zeros_like(h), h)
            gh = h @ k_h
            h_next = _gates(x @ k_i + b_i, gh, b_hn, h)
            if x_alt is None:
                return h_next, h_next
            return h_next, (h_next, _gates(x_alt @ k_i + b_i, gh, b_hn, h))

        return jax.lax.scan(step, h0, (xs, xs_alt, firsts))
