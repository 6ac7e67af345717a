"""OvercookedV2 (jaxmarl) on the five classic Overcooked layouts.

* obs: each agent's egocentric (2v+1)x(2v+1)x30 window (v = agent_view_size), uint8.
  jaxmarl returns int32, but every channel is a 0/1 mask, an ingredient count (<= 3), an
  agent count (<= N) or the pot timer (<= 20), so uint8 is lossless and 4x smaller in replay.
* state: agent 0's *unmasked* full-grid view from `env.get_obs_default`, (H, W, 30) uint8.
  OvercookedV2 has no world-state function. Each agent's full-grid view already holds the
  whole grid, both agents' positions, directions and inventories (own vs "other" channels),
  the pot timers and the recipe indicator; the views of different agents differ only in which
  agent is "self". Concatenating all N views would repeat the same information N times, so one
  view is a complete state. (What it lacks is the step counter; U's recurrent stream can
  count time, and the classic layouts have a single recipe, so nothing else is hidden.)
* reward: the shared sparse reward. jaxmarl sums the delivery rewards of all agents into one
  scalar and hands that *same* scalar to every agent, so the team reward is agent 0's entry,
  not the sum over agents (which would count each delivery N times): +20 per soup.
* shaped_reward: the sum over agents of `info["shaped_reward"][agent]`; those are per-agent
  bonuses for each agent's own interactions (onion into pot, plate/dish pick-up), so the sum
  counts each event once. Not annealed here: the trainer adds coef * shaped_reward.
* termination: OvercookedV2 episodes end only at max_steps, so done => truncated; terminated
  stays False (it is computed as "done before the time limit" to keep the two apart).
* auto-reset: done here (step_env, then reset on done) rather than through `env.step`,
  because the TimeStep needs the time-limit test from the pre-reset state.
"""
from __future__ import annotations

import jax.numpy as jnp

from decadqn_core.config import OVERCOOKED_V2_LAYOUTS, ConfigError, EnvConfig
from decadqn_core.envs._jaxmarl_common import make_jaxmarl
from decadqn_core.envs._overcooked_common import NUM_ACTIONS, overcooked_adapter
from decadqn_core.envs.base import EnvAdapter


def make(cfg: EnvConfig) -> EnvAdapter:
    if cfg.layout not in OVERCOOKED_V2_LAYOUTS:
        raise ConfigError(
            f"env.layout: unknown OvercookedV2 layout {cfg.layout!r}; valid choices: {list(OVERCOOKED_V2_LAYOUTS)}"
        )
    if cfg.agent_view_size < 0:
        raise ConfigError(f"env.agent_view_size: must be >= 0 (0: full grid), got {cfg.agent_view_size}")
    if cfg.max_steps < 1:
        raise ConfigError(f"env.max_steps: must be >= 1, got {cfg.max_steps}")

    env = make_jaxmarl(
        "overcooked_v2",
        layout=cfg.layout,
        # jaxmarl reads None as "no egocentric window"; 0 would slice an empty window.
        agent_view_size=cfg.agent_view_size or None,
        max_steps=cfg.max_steps,
    )
    if env.num_actions != NUM_ACTIONS:
        raise RuntimeError(f"jaxmarl OvercookedV2 has {env.num_actions} actions, expected {NUM_ACTIONS}")
    return overcooked_adapter(env, "overcooked_v2", cfg.max_steps,
                              lambda st, obs: env.get_obs_default(st)[0].astype(jnp.uint8))
