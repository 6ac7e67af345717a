"""The adapter body shared by Overcooked v1 and OvercookedV2: both are jaxmarl envs with six
always-available actions, one shared delivery reward (agent 0's entry: jaxmarl hands every
agent the same team sum), per-agent shaping bonuses in `info["shaped_reward"]` and episodes
that end only at max_steps. Auto-reset is done here (step_env, then reset on done) because
the TimeStep needs the time-limit test from the pre-reset state."""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core.envs._jaxmarl_common import select_tree, stack_agents
from decadqn_core.envs.base import EnvAdapter, EnvSpec, TimeStep, initial_timestep

NUM_ACTIONS = 6


def overcooked_adapter(env, name: str, max_steps: int,
                       state_of: Callable[[object, jax.Array], jax.Array]) -> EnvAdapter:
    """`state_of(env_state, stacked uint8 obs)` gives the critic's state for one env."""
    agents = tuple(env.agents)
    n = len(agents)
    avail = jnp.ones((n, NUM_ACTIONS), dtype=jnp.bool_)

    def obs_of(obs: dict) -> jax.Array:
        return stack_agents(obs, agents).astype(jnp.uint8)

    def reset(key: jax.Array):
        obs, st = env.reset(key)
        o = obs_of(obs)
        return st, initial_timestep(o, state_of(st, o), avail)

    def step(key: jax.Array, st, actions: jax.Array):
        k_step, k_reset = jax.random.split(key)
        acts = {a: actions[i] for i, a in enumerate(agents)}
        obs_st, st_st, rewards, dones, info = env.step_env(k_step, st, acts)
        done = dones["__all__"]
        at_limit = st_st.step >= env.max_steps
        obs_re, st_re = env.reset(k_reset)
        o_st, o_re = obs_of(obs_st), obs_of(obs_re)
        ts = TimeStep(
            obs=jnp.where(done, o_re, o_st),
            state=jnp.where(done, state_of(st_re, o_re), state_of(st_st, o_st)),
            avail=avail,
            first=done,
            reward=jnp.asarray(rewards[agents[0]], dtype=jnp.float32),
            shaped_reward=jnp.sum(stack_agents(info["shaped_reward"], agents)).astype(jnp.float32),
            terminated=done & ~at_limit,
            truncated=done & at_limit,
            won=jnp.bool_(False),
        )
        return select_tree(done, st_re, st_st), ts

    _, st_sd = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    obs_sd = jax.eval_shape(lambda k: obs_of(env.reset(k)[0]), jax.random.PRNGKey(0))
    state_sd = jax.eval_shape(state_of, st_sd, obs_sd)
    spec = EnvSpec(
        name=name, num_agents=n, obs_shape=tuple(obs_sd.shape[1:]), obs_dtype=np.uint8,
        state_shape=tuple(state_sd.shape), state_dtype=np.uint8, num_actions=NUM_ACTIONS,
        max_steps=max_steps, obs_kind="image", state_kind="image",
    )
    return EnvAdapter(spec=spec, reset=reset, step=step)
