"""The environment interface every adapter implements.

Adapters are pure functions over one environment; the trainer vmaps them. `step` resets
by itself when an episode ends, so the returned TimeStep then holds the first observation
of the next episode (`first=True`) while `reward`, `terminated`, `truncated` and `info`
describe the transition that just ended the old one.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    name: str
    num_agents: int
    obs_shape: tuple[int, ...]  # per agent
    obs_dtype: Any  # numpy dtype of stored observations
    state_shape: tuple[int, ...]
    state_dtype: Any
    num_actions: int
    max_steps: int
    # "image" observations go through the CNN embedder, "vector" through one Dense layer.
    obs_kind: str
    state_kind: str


class TimeStep(NamedTuple):
    obs: jax.Array  # [N, *obs_shape]
    state: jax.Array  # [*state_shape]
    avail: jax.Array  # [N, A] bool
    first: jax.Array  # [] bool: obs starts an episode
    reward: jax.Array  # [] f32: team reward of the transition that led here (sparse, scaled)
    shaped_reward: jax.Array  # [] f32: team shaping bonus of that transition (0 where none)
    terminated: jax.Array  # [] bool: that transition ended the episode by the task
    truncated: jax.Array  # [] bool: that transition ended it by the time limit (and not the task)
    won: jax.Array  # [] bool: SMAX win flag of the episode that just ended (False elsewhere)


@dataclasses.dataclass(frozen=True)
class EnvAdapter:
    spec: EnvSpec
    # reset(key) -> (env_state, TimeStep) with first=True and zero reward.
    reset: Callable[[jax.Array], tuple[Any, TimeStep]]
    # step(key, env_state, actions[N] int32) -> (env_state, TimeStep); auto-resets.
    step: Callable[[jax.Array, Any, jax.Array], tuple[Any, TimeStep]]


def zeros_like_spec_obs(spec: EnvSpec) -> np.ndarray:
    return np.zeros((spec.num_agents, *spec.obs_shape), dtype=spec.obs_dtype)


def initial_timestep(obs, state, avail) -> TimeStep:
    return TimeStep(
        obs=obs, state=state, avail=avail,
        first=jnp.bool_(True), reward=jnp.float32(0.0), shaped_reward=jnp.float32(0.0),
        terminated=jnp.bool_(False), truncated=jnp.bool_(False), won=jnp.bool_(False),
    )
