"""Shared checks for every environment adapter."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core.envs.base import EnvAdapter, TimeStep


def check_timestep(adapter: EnvAdapter, ts: TimeStep, batch: tuple[int, ...] = ()) -> None:
    spec = adapter.spec
    n, a = spec.num_agents, spec.num_actions
    assert ts.obs.shape == (*batch, n, *spec.obs_shape)
    assert ts.obs.dtype == spec.obs_dtype
    assert ts.state.shape == (*batch, *spec.state_shape)
    assert ts.state.dtype == spec.state_dtype
    assert ts.avail.shape == (*batch, n, a)
    assert ts.avail.dtype == jnp.bool_
    for name in ("first", "terminated", "truncated", "won"):
        field = getattr(ts, name)
        assert field.shape == batch and field.dtype == jnp.bool_, name
    for name in ("reward", "shaped_reward"):
        field = getattr(ts, name)
        assert field.shape == batch and field.dtype == jnp.float32, name


def random_available_actions(key: jax.Array, avail: jax.Array) -> jax.Array:
    """One uniformly random available action per agent; works batched over leading axes."""
    logits = jnp.where(avail, 0.0, -jnp.inf)
    return jax.random.categorical(key, logits, axis=-1).astype(jnp.int32)


def rollout(adapter: EnvAdapter, key: jax.Array, num_envs: int, num_steps: int, actions_fn=None):
    """jit(vmap) reset, then a jitted scan of num_steps vmapped steps; returns (reset_ts, stacked TimeSteps)."""
    actions_fn = actions_fn or random_available_actions
    reset = jax.jit(jax.vmap(adapter.reset))
    step = jax.vmap(adapter.step)

    key, k_reset = jax.random.split(key)
    env_state, ts0 = reset(jax.random.split(k_reset, num_envs))

    @jax.jit
    def run(env_state, ts, key):
        def body(carry, k):
            env_state, ts = carry
            k_act, k_step = jax.random.split(k)
            actions = actions_fn(k_act, ts.avail)
            env_state, ts = step(jax.random.split(k_step, num_envs), env_state, actions)
            return (env_state, ts), ts

        _, traj = jax.lax.scan(body, (env_state, ts), jax.random.split(key, num_steps))
        return traj

    return ts0, run(env_state, ts0, key)


def check_episode_boundaries(traj: TimeStep) -> None:
    """`first` at t+1 exactly when step t ended an episode; never both terminated and truncated."""
    first = np.asarray(traj.first)
    done = np.asarray(traj.terminated) | np.asarray(traj.truncated)
    # traj[t] is the TimeStep returned by step t; its `first` says step t ended an episode.
    np.testing.assert_array_equal(first, done)
    assert not np.any(np.asarray(traj.terminated) & np.asarray(traj.truncated))

