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

from decadqn_core.config import OVERCOOKED_V1_LAYOUTS, ConfigError, EnvConfig
from decadqn_core.envs._jaxmarl_common import import_jaxmarl, make_jaxmarl
from decadqn_core.envs._overcooked_common import NUM_ACTIONS, overcooked_adapter
from decadqn_core.envs.base import EnvAdapter


def make(cfg: EnvConfig) -> EnvAdapter:
    import_jaxmarl()  # first: its import-time print()s go to stderr
    from jaxmarl.environments.overcooked import overcooked_layouts

    if cfg.layout not in OVERCOOKED_V1_LAYOUTS or cfg.layout not in overcooked_layouts:
        raise ConfigError(
            f"env.layout: unknown Overcooked layout {cfg.layout!r}; valid choices: {list(OVERCOOKED_V1_LAYOUTS)}"
        )
    if cfg.max_steps < 1:
        raise ConfigError(f"env.max_steps: must be >= 1, got {cfg.max_steps}")

    env = make_jaxmarl("overcooked", layout=overcooked_layouts[cfg.layout], max_steps=cfg.max_steps)
    if len(env.action_set) != NUM_ACTIONS:
        raise RuntimeError(f"jaxmarl Overcooked has {len(env.action_set)} actions, expected {NUM_ACTIONS}")
    # Fully observable: agent 0's grid is the whole state.
    return overcooked_adapter(env, "overcooked", cfg.max_steps, lambda st, obs: obs[0])
