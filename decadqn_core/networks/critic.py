"""Dec-ADQN's centralized critic U(tau, s, u) (paper Appendix B, Fig. 4).

Per-agent observation embeddings (one embedder shared by the agents) are concatenated and
run through a GRU over the joint observation stream; the global state has its own embedder;
the joint one-hot action goes through a Dense action embedder. By default the action
embedding is concatenated after the GRU, which is what the paper's 3073-parameter
OvercookedV2 mixer implies (Dense(1) over 3 x 1024); `action_into_rnn` feeds it into the
GRU instead, as the paper's text reads. The mixer is one Dense layer (OvercookedV2) or a
two-layer MLP (SMAX).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from decadqn_core.networks.layers import ResetGRU, embedder


class CriticU(nn.Module):
    obs_kind: str
    state_kind: str
    hidden: int
    conv_channels: int
    width: int
    num_agents: int
    num_actions: int
    action_into_rnn: bool = False
    mixer_hidden: int = 0

    @nn.compact
    def __call__(self, h0, obs, state, action, alt_action, first):
        """h0 [B, W]; obs [T, B, N, *obs]; state [T, B, *s]; action, alt_action [T, B, N]; first [T, B].

        Returns (h_T, U(tau_t, s_t, action_t) [T, B], U(tau_t, s_t, alt_action_t) [T, B]); the
        alternative shares the history of taken actions up to t-1.
        """
        T, B = first.shape
        e = embedder(self.obs_kind, self.hidden, self.conv_channels, "obs_embedder")(obs)
        e = e.reshape((T, B, self.num_agents * self.hidden))
        act_dense = nn.Dense(self.width, name="action_embedder")

        def embed_action(u):
            onehot = jax.nn.one_hot(u, self.num_actions).reshape((T, B, self.num_agents * self.num_actions))
            return nn.relu(act_dense(onehot))

        a, a_alt = embed_action(action), embed_action(alt_action)
        s = embedder(self.state_kind, self.width, self.conv_channels, "state_embedder")(state)
        if self.action_into_rnn:
            h, (y, y_alt) = ResetGRU(self.width, alt=True, name="rnn")(
                h0, jnp.concatenate([e, a], -1), first, jnp.concatenate([e, a_alt], -1)
            )
            z, z_alt = jnp.concatenate([y, s], -1), jnp.concatenate([y_alt, s], -1)
        else:
            h, y = ResetGRU(self.width, name="rnn")(h0, e, first)
            z, z_alt = jnp.concatenate([y, s, a], -1), jnp.concatenate([y, s, a_alt], -1)
        mixer = _Mixer(self.mixer_hidden, name="mixer")
        return h, mixer(z)[..., 0], mixer(z_alt)[..., 0]


class _Mixer(nn.Module):
    hidden: int

    @nn.compact
    def __call__(self, z):
        if self.hidden > 0:
            z = nn.relu(nn.Dense(self.hidden, name="dense_0")(z))
        return nn.Dense(1, name="out")(z)
