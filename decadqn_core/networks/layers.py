"""Building blocks shared by the agent network and the critic."""
from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp


class ImageEmbedder(nn.Module):
    """Two 3x3 convolutions then one Dense layer, over any number of leading axes.

    SAME padding keeps the grid, so the Dense layer's size follows the observation's cells.
    """

    features: int
    channels: int = 32

    @nn.compact
    def __call__(self, x):
        lead, grid = x.shape[:-3], x.shape[-3:]
        x = x.reshape((-1, *grid)).astype(jnp.float32)
        x = nn.relu(nn.Conv(self.channels, (3, 3), padding="SAME", name="conv_0")(x))
        x = nn.relu(nn.Conv(self.channels, (3, 3), padding="SAME", name="conv_1")(x))
        x = x.reshape((x.shape[0], -1))
        x = nn.relu(nn.Dense(self.features, name="dense")(x))
        return x.reshape((*lead, self.features))


class VectorEmbedder(nn.Module):
    features: int

    @nn.compact
    def __call__(self, x):
        # Orthogonal(1) kernel, zero bias: JaxMARL's RNN Q-network.
        dense = nn.Dense(self.features, kernel_init=nn.initializers.orthogonal(1.0), name="dense")
        return nn.relu(dense(x.astype(jnp.float32)))


def embedder(kind: str, features: int, channels: int, name: str) -> nn.Module:
    if kind == "image":
        return ImageEmbedder(features, channels, name=name)
    if kind == "vector":
        return VectorEmbedder(features, name=name)
    raise ValueError(f"unknown embedder kind {kind!r}; valid choices: ['image', 'vector']")


class _GRUStep(nn.Module):
    """One time step: reset the carry where an episode starts, then the GRU cell.

    With `alt`, the same cell is also applied to an alternative input from the same carry, so
    that a critic can be evaluated at a counterfactual current action without disturbing the
    history built from the taken ones.
    """

    features: int
    alt: bool = False

    @nn.compact
    def __call__(self, h, inputs):
        if self.alt:
            x, x_alt, first = inputs
        else:
            x, first = inputs
        h = jnp.where(first[..., None], jnp.zeros_like(h), h)
        cell = nn.GRUCell(self.features, name="cell")
        h_next, y = cell(h, x)
        if self.alt:
            _, y_alt = cell(h, x_alt)
            return h_next, (y, y_alt)
        return h_next, y


class ResetGRU(nn.Module):
    """GRU over a time-major sequence [T, B, F] whose carry resets on `first` [T, B]."""

    features: int
    alt: bool = False

    @nn.compact
    def __call__(self, h0, xs, firsts, xs_alt=None):
        scan = nn.scan(
            _GRUStep, variable_broadcast="params", split_rngs={"params": False}, in_axes=0, out_axes=0
        )(self.features, self.alt, name="gru")
        inputs = (xs, xs_alt, firsts) if self.alt else (xs, firsts)
        return scan(h0, inputs)
