"""Value-factorization mixers of the baselines: QMIX (monotonic hypernetwork) and QPLEX
(duplex dueling with attention-weighted advantages). Both map per-agent utilities and the
global state to Q_tot and are monotonic in every Q_i, so IGM holds."""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


def _flat_state(state, lead_ndim):
    return state.reshape((*state.shape[:lead_ndim], -1)).astype(jnp.float32)


class QMixMixer(nn.Module):
    num_agents: int
    embed_dim: int = 64
    hypernet_hidden: int = 256
    init_scale: float = 0.001

    @nn.compact
    def __call__(self, q, state):
        """q [..., N] chosen utilities, state [..., *s] -> Q_tot [...]."""
        s = _flat_state(state, q.ndim - 1)
        init = nn.initializers.orthogonal(self.init_scale)

        def hyper(out, name):
            x = nn.relu(nn.Dense(self.hypernet_hidden, name=f"{name}_0")(s))
            return nn.Dense(out, kernel_init=init, name=f"{name}_1")(x)

        w1 = jnp.abs(hyper(self.num_agents * self.embed_dim, "hyper_w1"))
        w1 = w1.reshape((*q.shape[:-1], self.num_agents, self.embed_dim))
        b1 = nn.Dense(self.embed_dim, kernel_init=init, name="hyper_b1")(s)
        hidden = nn.elu(jnp.einsum("...n,...ne->...e", q, w1) + b1)
        w2 = jnp.abs(hyper(self.embed_dim, "hyper_w2"))
        b2 = nn.Dense(1, kernel_init=init, name="hyper_b2_1")(
            nn.relu(nn.Dense(self.embed_dim, name="hyper_b2_0")(s))
        )[..., 0]
        return jnp.sum(hidden * w2, -1) + b2


class QPlexMixer(nn.Module):
    """Q_tot = sum_i V_i' + sum_i lambda_i(s, u) * (Q_i' - V_i').

    Q_i' = w_i(s) Q_i + b_i(s) and V_i' = w_i(s) V_i + b_i(s) with w_i > 0 (transformation
    network); lambda_i > 0 from `heads` attention-like heads over the state and the joint action.
    Since Q_i' - V_i' <= 0 with equality at the greedy action, the joint greedy action is the
    tuple of individual greedy actions.
    """

    num_agents: int
    num_actions: int
    heads: int = 4
    embed_dim: int = 64

    @nn.compact
    def __call__(self, q, v, state, action):
        """q, v [..., N] chosen utilities and max utilities; state [..., *s]; action [..., N]."""
        s = _flat_state(state, q.ndim - 1)
        w = jnp.abs(nn.Dense(self.num_agents, name="transform_w")(
            nn.relu(nn.Dense(self.embed_dim, name="transform_w_0")(s)))) + 1e-10
        b = nn.Dense(self.num_agents, name="transform_b")(
            nn.relu(nn.Dense(self.embed_dim, name="transform_b_0")(s)))
        q_t, v_t = w * q + b, w * v + b
        u = jax.nn.one_hot(action, self.num_actions).reshape((*action.shape[:-1], -1))
        su = jnp.concatenate([s, u], -1)
        lam = 0.0
        for k in range(self.heads):
            key = jnp.abs(nn.Dense(1, name=f"head{k}_key")(
                nn.relu(nn.Dense(self.embed_dim, name=f"head{k}_key_0")(s)))) + 1e-10
            agents = nn.sigmoid(nn.Dense(self.num_agents, name=f"head{k}_agents")(s))
            acts = nn.sigmoid(nn.Dense(self.num_agents, name=f"head{k}_action")(su))
            lam = lam + key * agents * acts
        lam = lam + 1e-10
        return jnp.sum(v_t, -1) + jnp.sum(lam * (q_t - v_t), -1)
