"""Overcooked (jaxmarl's original, "v1"), for the paper's Appendix C.

* layouts: our five names are jaxmarl's `overcooked_layouts` keys one to one.
* obs: each agent's fully observable (H, W, 26) grid, uint8 (jaxmarl already returns uint8:
  0/1 masks, onion counts <= 3, the pot timer <= 20, and an urgency layer).
  Note jaxmarl's `obs_shape` attribute says (W, H, 26) while the arrays are (H, W, 26); the
  spec is taken from the arrays.
* state: agent 0's observation, (H, W, 26) uint8. The game is fully observable: each agent's
  grid holds both agents' positions and directions, what they carry (drawn at their cells),
  pots, loose items and time urgency; agent 1's grid is the same with the two agents'
  channels swapped. One of them is therefore a complete state.
* reward: jaxmarl sums both agents' delivery rewards into one scalar and gives it to each
  agent, so the team reward is agent 0's entry (+20 per soup, counted once).
* shaped_reward: the sum of the two agents' `info["shaped_reward"]` entries (each agent's own
  placement / pick-up bonuses), not annealed here.
* termination: episodes end only at max_steps: done => truncated, terminated stays False.
* resets: jaxmarl v1 redraws both agents' orientations at every reset (positions are fixed).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core.config import OVERCOOKED_V1_LAYOUTS, ConfigError, EnvConfig
from decadqn_core.envs._jaxmarl_common import make_jaxmarl, select_tree, stack_agents
from decadqn_core.envs.base import EnvAdapter, EnvSpec, TimeStep, initial_timestep

NUM_ACTIONS = 6


def make(cfg: EnvConfig) -> EnvAdapter:
    from jaxmarl.environments.overcooked import overcooked_layouts

    if cfg.layout not in OVERCOOKED_V1_LAYOUTS or cfg.layout not in overcooked_layouts:
        raise ConfigError(
            f"env.layout: unknown Overcooked layout {cfg.layout!r}; valid choices: {list(OVERCOOKED_V1_LAYOUTS)}"
        )
    if cfg.max_steps < 1:
        raise ConfigError(f"env.max_steps: must be >= 1, got {cfg.max_steps}")

    env = make_jaxmarl("overcooked", layout=overcooked_layouts[cfg.layout], max_steps=cfg.max_steps)
    agents = tuple(env.agents)
    n = len(agents)
    if len(env.action_set) != NUM_ACTIONS:
        raise RuntimeError(f"jaxmarl Overcooked has {len(env.action_set)} actions, expected {NUM_ACTIONS}")
    avail = jnp.ones((n, NUM_ACTIONS), dtype=jnp.bool_)

    def obs_of(obs: dict) -> jax.Array:
        return stack_agents(obs, agents).astype(jnp.uint8)

    def reset(key: jax.Array):
        obs, st = env.reset(key)
        o = obs_of(obs)
        return st, initial_timestep(o, o[0], avail)

    def step(key: jax.Array, st, actions: jax.Array):
        k_step, k_reset = jax.random.split(key)
        acts = {a: actions[i] for i, a in enumerate(agents)}
        obs_st, st_st, rewards, dones, info = env.step_env(k_step, st, acts)
        done = dones["__all__"]
        at_limit = st_st.step >= env.max_steps
        obs_re, st_re = env.reset(k_reset)
        obs = jnp.where(done, obs_of(obs_re), obs_of(obs_st))
        ts = TimeStep(
            obs=obs,
            state=obs[0],
            avail=avail,
            first=done,
            reward=jnp.asarray(rewards[agents[0]], dtype=jnp.float32),
            shaped_reward=jnp.sum(stack_agents(info["shaped_reward"], agents)).astype(jnp.float32),
            terminated=done & ~at_limit,
            truncated=done & at_limit,
            won=jnp.bool_(False),
        )
        return select_tree(done, st_re, st_st), ts

    obs_sd, _ = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    obs_shape = tuple(obs_sd[agents[0]].shape)
    spec = EnvSpec(
        name="overcooked",
        num_agents=n,
        obs_shape=obs_shape,
        obs_dtype=np.uint8,
        state_shape=obs_shape,
        state_dtype=np.uint8,
        num_actions=NUM_ACTIONS,
        max_steps=cfg.max_steps,
        obs_kind="image",
        state_kind="image",
    )
    return EnvAdapter(spec=spec, reset=reset, step=step)
