"""Dec-ADQN's centralized critic U(tau, s, u) (paper Appendix B, Fig. 4).

Per-agent observation embeddings (one embedder shared by the agents) are concatenated; the
joint one-hot action goes through a Dense action embedder; the global state through its own
embedder. A GRU runs over the joint observation stream, with the action embedding either in
its input (`action_into_rnn`: the paper's text, the authors' SMAX U) or concatenated after
it (the authors' OvercookedV2 U, whose 3073-parameter mixer Table 2 counts). The mixer is
`mixer_layers` hidden ReLU layers and a Dense(1) over [GRU output, state embedding(, action
embedding)].

With the action after the GRU and no hidden mixer layer, U(tau, s, u) = f(tau) + g(s) + h(u):
the value of a joint action cannot depend on the state or the history. That is the paper's
OvercookedV2 U, kept as its default; `action_into_rnn` or `mixer_layers > 0` is the
non-additive ablation (docs/algorithms.md).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from decadqn_core.networks.init import orthogonal
from decadqn_core.networks.layers import ResetGRU, embedder


class CriticU(nn.Module):
    obs_kind: str
    state_kind: str
    hidden: int
    conv_channels: int
    width: int  # the GRU's
    state_width: int
    action_width: int
    num_agents: int
    num_actions: int
    action_into_rnn: bool = False
    action_relu: bool = False
    mixer_layers: int = 0
    mixer_hidden: int = 0
    # "authors": every Dense orthogonal(init_scale), the observation embedding's bias 1.0
    # (adqn_rnn322.py); "ours": orthogonal(1) embedders, flax defaults for the rest.
    init_style: str = "ours"
    init_scale: float = 0.001
    gru_products: str = "auto"

    def _dense_init(self, bias: float = 0.0) -> tuple | None:
        if self.init_style != "authors":
            return None
        return orthogonal(self.init_scale), nn.initializers.constant(bias)

    @nn.compact
    def __call__(self, h0, obs, state, action, alt_action, first):
        """h0 [B, W]; obs [T, B, N, *obs]; state [T, B, *s]; action, alt_action [T, B, N]; first [T, B].

        Returns (h_T, U(tau_t, s_t, action_t) [T, B], U(tau_t, s_t, alt_action_t) [T, B]); the
        alternative shares the history of taken actions up to t-1, and is None when
        alt_action is.
        """
        T, B = first.shape
        e = embedder(self.obs_kind, self.hidden, self.conv_channels, "obs_embedder", self._dense_init(1.0))(obs)
        e = e.reshape((T, B, self.num_agents * self.hidden))
        init = self._dense_init()
        dense_kw = {} if init is None else {"kernel_init": init[0], "bias_init": init[1]}
        act_dense = nn.Dense(self.action_width, name="action_embedder", **dense_kw)

        def embed_action(u):
            onehot = jax.nn.one_hot(u, self.num_actions).reshape((T, B, self.num_agents * self.num_actions))
            a = act_dense(onehot)
            return nn.relu(a) if self.action_relu else a

        # The alternative is optional: the online U of the loss needs only the taken actions,
        # and skipping it saves a GRU's worth of gates per step.
        a = embed_action(action)
        a_alt = None if alt_action is None else embed_action(alt_action)
        s = embedder(self.state_kind, self.state_width, self.conv_channels, "state_embedder", init)(state)
        if self.action_into_rnn:
            x_alt = None if a_alt is None else jnp.concatenate([e, a_alt], -1)
            h, ys = ResetGRU(self.width, self.gru_products, name="rnn")(h0, jnp.concatenate([e, a], -1), first, x_alt)
            y, y_alt = ys if x_alt is not None else (ys, None)
            z = jnp.concatenate([y, s], -1)
            z_alt = None if y_alt is None else jnp.concatenate([y_alt, s], -1)
        else:
            h, y = ResetGRU(self.width, self.gru_products, name="rnn")(h0, e, first)
            z = jnp.concatenate([y, s, a], -1)
            z_alt = None if a_alt is None else jnp.concatenate([y, s, a_alt], -1)
        mixer = _Mixer(self.mixer_layers, self.mixer_hidden, init, name="mixer")
        return h, mixer(z)[..., 0], (None if z_alt is None else mixer(z_alt)[..., 0])


class _Mixer(nn.Module):
    layers: int
    hidden: int
    dense_init: tuple | None = None

    @nn.compact
    def __call__(self, z):
        kw = {} if self.dense_init is None else {"kernel_init": self.dense_init[0], "bias_init": self.dense_init[1]}
        for i in range(self.layers):
            z = nn.relu(nn.Dense(self.hidden, name=f"dense_{i}", **kw)(z))
        return nn.Dense(1, name="out", **kw)(z)
