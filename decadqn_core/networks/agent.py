"""The individual agent network Q_i(tau_i, .): embedder -> GRU -> Dense to Q-values.

Identical for every algorithm (paper Appendix F). One parameter set shared by the agents
(JaxMARL and the authors; SMAX appends a one-hot agent id to each observation) or one set per
agent stacked on a leading agent axis; see `AgentNetwork`.
"""
from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from decadqn_core.networks.init import orthogonal
from decadqn_core.networks.layers import ResetGRU, embedder


class AgentQ(nn.Module):
    obs_kind: str
    hidden: int
    conv_channels: int
    num_actions: int
    gru_products: str = "auto"

    @nn.compact
    def __call__(self, h0, obs, first):
        """h0 [B, H], obs [T, B, *obs], first [T, B] -> (h_T [B, H], q [T, B, A])."""
        e = embedder(self.obs_kind, self.hidden, self.conv_channels, "obs_embedder")(obs)
        h, out = ResetGRU(self.hidden, self.gru_products, name="rnn")(h0, e, first)
        q = nn.Dense(self.num_actions, kernel_init=orthogonal(1.0), name="q_head")(out)
        return h, q


@dataclasses.dataclass(frozen=True)
class AgentNetwork:
    """N agents' Q networks, independent parameters stacked on axis 0 (or one shared set)."""

    module: AgentQ
    num_agents: int
    shared: bool = False
    agent_id: bool = False

    def with_id(self, obs):
        """obs [..., N, *obs] -> the network's input: the one-hot agent id appended to a vector
        observation, or as N constant channels of an image one."""
        if not self.agent_id:
            return obs
        N = self.num_agents
        inner = obs.shape[obs.ndim - (3 if self.module.obs_kind == "image" else 1):]
        lead = obs.shape[:obs.ndim - len(inner) - 1]
        ids = jnp.eye(N, dtype=jnp.float32)
        if self.module.obs_kind == "image":
            ids = jnp.broadcast_to(ids[:, None, None, :], (N, *inner[:-1], N))
        ids = jnp.broadcast_to(ids, (*lead, *ids.shape))
        return jnp.concatenate([obs.astype(jnp.float32), ids], -1)

    @property
    def hidden(self) -> int:
        return self.module.hidden

    def init(self, key, obs_shape):
        # One program instead of an eagerly compiled op per initialiser.
        return self._init_program(key, tuple(obs_shape))

    @functools.cached_property
    def _init_program(self):
        return jax.jit(self._init, static_argnums=1)

    def _init(self, key, obs_shape):
        dummy_obs = self.with_id(jnp.zeros((1, 1, self.num_agents, *obs_shape), jnp.float32))[:, :, 0]
        dummy_h = jnp.zeros((1, self.hidden))
        dummy_first = jnp.zeros((1, 1), bool)
        if self.shared:
            return self.module.init(key, dummy_h, dummy_obs, dummy_first)
        keys = jax.random.split(key, self.num_agents)
        return jax.vmap(lambda k: self.module.init(k, dummy_h, dummy_obs, dummy_first))(keys)

    def initial_state(self, batch_shape) -> jax.Array:
        return jnp.zeros((*batch_shape, self.num_agents, self.hidden), jnp.float32)

    def apply(self, params, h0, obs, first):
        """h0 [B, N, H], obs [T, B, N, *obs], first [T, B] (or [T, B, N]: each agent's own
        resets) -> (h_T [B, N, H], q [T, B, N, A])."""
        obs = self.with_id(obs)
        per_agent = first.ndim == 3
        if self.shared:
            # One parameter set: the agents are just more batch rows.
            T, B = first.shape[:2]
            N = self.num_agents
            obs_b = obs.reshape((T, B * N, *obs.shape[3:]))
            first_b = first.reshape((T, B * N)) if per_agent else jnp.repeat(first, N, axis=1)
            h, q = self.module.apply(params, h0.reshape((B * N, -1)), obs_b, first_b)
            return h.reshape((B, N, -1)), q.reshape((T, B, N, -1))
        # Independent parameters: one call per agent, unrolled. vmapping over stacked
        # parameters turns the convolutions into grouped ones, which XLA's CPU backend runs
        # (and differentiates) several times slower.
        outs = [
            self.module.apply(jax.tree_util.tree_map(lambda x: x[i], params),  # noqa: B023 - used at once
                              h0[..., i, :], obs[:, :, i], first[..., i] if per_agent else first)
            for i in range(self.num_agents)
        ]
        return jnp.stack([o[0] for o in outs], -2), jnp.stack([o[1] for o in outs], 2)

    def step(self, params, h, obs, first):
        """One step for acting: h [B, N, H], obs [B, N, *obs], first [B] -> (h', q [B, N, A])."""
        h2, q = self.apply(params, h, obs[None], first[None])
        return h2, q[0]
