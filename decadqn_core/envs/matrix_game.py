"""A cooperative one-step matrix game for two agents.

Each episode is a single joint action (u_0, u_1) rewarded with payoff[u_0][u_1], shared by
the team. Its value lies in being solvable by hand: the algorithms' fixed points on it can be
checked exactly. A rectangular table is allowed: both agents get max(rows, cols) action slots
and the agent with fewer actions has the surplus masked out in `avail`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core.config import ConfigError, EnvConfig
from decadqn_core.envs.base import EnvAdapter, EnvSpec, TimeStep, initial_timestep

NUM_AGENTS = 2


def _check_payoff(payoff) -> np.ndarray:
    rows = [tuple(r) for r in payoff]
    if len(rows) == 0 or len(rows[0]) == 0 or len({len(r) for r in rows}) != 1:
        raise ConfigError("env.payoff: expected a non-empty rectangular table payoff[u_0][u_1]")
    table = np.asarray(rows, dtype=np.float32)
    if not np.all(np.isfinite(table)):
        raise ConfigError("env.payoff: every entry must be a finite number")
    return table


def make(cfg: EnvConfig) -> EnvAdapter:
    table = _check_payoff(cfg.payoff)
    n_rows, n_cols = table.shape
    num_actions = max(n_rows, n_cols)
    avail_np = np.zeros((NUM_AGENTS, num_actions), dtype=bool)
    avail_np[0, :n_rows] = True
    avail_np[1, :n_cols] = True

    spec = EnvSpec(
        name="matrix_game",
        num_agents=NUM_AGENTS,
        obs_shape=(NUM_AGENTS,),
        obs_dtype=np.float32,
        state_shape=(1,),
        state_dtype=np.float32,
        num_actions=num_actions,
        max_steps=1,
        obs_kind="vector",
        state_kind="vector",
    )

    payoff = jnp.asarray(table)
    # One-hot agent ids: the only thing that tells the two agents apart when parameters are shared.
    obs = jnp.eye(NUM_AGENTS, dtype=jnp.float32)
    # A non-zero constant, so that a state embedder without bias still sees a signal.
    state = jnp.ones((1,), dtype=jnp.float32)
    avail = jnp.asarray(avail_np)

    def reset(key: jax.Array):
        del key  # the game has no randomness
        # Nothing persists between episodes; a placeholder keeps the (state, TimeStep) contract.
        return jnp.int32(0), initial_timestep(obs, state, avail)

    def step(key: jax.Array, env_state, actions: jax.Array):
        del key
        actions = jnp.asarray(actions, dtype=jnp.int32)
        # An unavailable action (outside the table) is clipped to the last row/column rather
        # than read out of bounds; callers are expected to respect `avail`.
        u0 = jnp.clip(actions[0], 0, n_rows - 1)
        u1 = jnp.clip(actions[1], 0, n_cols - 1)
        ts = TimeStep(
            obs=obs, state=state, avail=avail,
            first=jnp.bool_(True),  # every step starts a new one-step episode
            reward=payoff[u0, u1],
            shaped_reward=jnp.float32(0.0),
            terminated=jnp.bool_(True),
            truncated=jnp.bool_(False),
            won=jnp.bool_(False),
        )
        return env_state, ts

    return EnvAdapter(spec=spec, reset=reset, step=step)
