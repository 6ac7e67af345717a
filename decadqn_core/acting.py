"""Decentralized acting: each agent picks from its own Q_i, masked by its available actions.

Only agent parameters and local observations enter here; U and the global state never do.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from decadqn_core.algos.common import greedy
from decadqn_core.config import Config
from decadqn_core.networks.agent import AgentNetwork


def epsilon(cfg: Config, env_step):
    """Linear decay from eps_start to eps_finish over the first eps_decay of all env steps."""
    t = cfg.train
    horizon = max(1.0, t.eps_decay * t.total_timesteps)
    frac = jnp.clip(jnp.asarray(env_step, jnp.float32) / horizon, 0.0, 1.0)
    return t.eps_start + frac * (t.eps_finish - t.eps_start)


def shaping_coef(cfg: Config, env_step):
    """Weight of the shaped reward: 1 at the start, 0 after rew_shaping_horizon env steps."""
    horizon = cfg.env.rew_shaping_horizon
    if horizon <= 0:
        return jnp.float32(0.0)
    return jnp.clip(1.0 - jnp.asarray(env_step, jnp.float32) / horizon, 0.0, 1.0)


def select_actions(agent: AgentNetwork, params, h, obs, first, avail, eps, key):
    """h [B, N, H], obs [B, N, *obs], first [B], avail [B, N, A] -> (h', actions [B, N] int32)."""
    h, q = agent.step(params, h, obs, first)
    k_explore, k_random = jax.random.split(key)
    best = greedy(q, avail)
    # Uniform over each agent's available actions.
    logits = jnp.where(avail, 0.0, -jnp.inf)
    random = jax.random.categorical(k_random, logits).astype(jnp.int32)
    explore = jax.random.uniform(k_explore, best.shape) < eps
    return h, jnp.where(explore, random, best)
