"""SMAX (jaxmarl) against the built-in heuristic enemy.

* obs: each ally's unit-list observation, [N, obs_dim] float32; agents are the allies only.
* state: jaxmarl's world state (`obs["world_state"]`, = `get_world_state`), float32: every
  unit's health, position, cooldown and type bits, plus teams and types.
* avail: `get_avail_actions` stacked [N, A] as bool. A dead ally keeps only "stop" available,
  so every row has at least one available action.
* reward: the allies' shared team reward (every ally gets the same: the enemy health lost this
  step as a fraction, +1 on a win) times `cfg.reward_scale`; agent 0's entry, not the sum.
* termination: `terminated` when the battle is decided (one team, or both, eliminated);
  `truncated` when the time limit is hit without a decision. jaxmarl tests its time limit
  *before* incrementing the step counter, so its episodes run max_steps + 1 steps; the adapter
  ends them itself after exactly `T` steps, T = min(cfg.max_steps, 100). (100 is the SMAX
  benchmark's limit; EnvConfig.max_steps defaults to OvercookedV2's 400, so larger values are
  clamped rather than silently lengthening battles, and smaller ones shorten them, for tests.)
* won: all enemies dead and at least one ally alive at the end of the episode (a mutual wipe is
  a draw). SMAXLogWrapper infers it from `reward >= 1`, which breaks once rewards are scaled;
  here it comes from the unit_alive flags of the final, pre-reset state.
* Appendix D ablations (smacv2_* maps only): jaxmarl draws unit types uniformly over the six
  types for the allies and mirrors them onto the enemies (`UniformUnitTypeDistribution`), and
  start positions from a 50/50 surround-or-reflect distribution
  (`SurroundAndReflectPositionDistribution`), fresh at every reset. `fix_unit_types` freezes
  one draw of the types (key FIXED_DRAW_SEED) into the Scenario and turns type generation off;
  `fix_start_positions` freezes one draw of the positions and puts every unit there after each
  reset. Freezing a draw of jaxmarl's own distributions removes the randomness and nothing
  else (turning position generation off instead would switch to SMAC's two-cluster layout,
  which still jitters every reset).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core.config import SMAX_MAPS, ConfigError, EnvConfig
from decadqn_core.envs._jaxmarl_common import import_jaxmarl, select_tree, stack_agents
from decadqn_core.envs.base import EnvAdapter, EnvSpec, TimeStep, initial_timestep

SMAX_TIME_LIMIT = 100
FIXED_DRAW_SEED = 0


def _scenario_and_positions(cfg: EnvConfig):
    """The jaxmarl Scenario for cfg.map with the ablations applied, and frozen positions or None."""
    import_jaxmarl()  # first: its import-time print()s go to stderr
    from jaxmarl.environments.smax import map_name_to_scenario
    from jaxmarl.environments.smax.distributions import (
        SurroundAndReflectPositionDistribution,
        UniformUnitTypeDistribution,
    )
    from jaxmarl.environments.smax.smax_env import SMAX, Scenario

    base = map_name_to_scenario(cfg.map)
    ablate = cfg.fix_unit_types or cfg.fix_start_positions
    if ablate and not (base.smacv2_unit_type_generation and base.smacv2_position_generation):
        raise ConfigError(
            f"env.fix_unit_types/fix_start_positions: map {cfg.map!r} is not randomised; "
            f"only {[m for m in SMAX_MAPS if m.startswith('smacv2')]} are"
        )
    if not ablate:
        return base, None

    # Map size and unit radii as the SMAX defaults (HeuristicEnemySMAX is built with them).
    defaults = SMAX(scenario=base)
    n_a, n_e = base.num_allies, base.num_enemies
    key = jax.random.PRNGKey(FIXED_DRAW_SEED)
    unit_types = base.unit_types
    if cfg.fix_unit_types:
        unit_types = UniformUnitTypeDistribution(
            n_a, n_e, defaults.map_width, defaults.map_height, len(defaults.unit_type_names)
        ).generate(key)
    positions = None
    if cfg.fix_start_positions:
        positions = np.asarray(
            SurroundAndReflectPositionDistribution(n_a, n_e, defaults.map_width, defaults.map_height).generate(key)
        )
        # SMAX pushes overlapping units apart at reset by an amount that depends on their radii,
        # i.e. on their (maybe random) types; frozen positions with no overlap at the largest
        # radius stay exactly where they are whatever the types.
        dist = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
        np.fill_diagonal(dist, np.inf)
        max_radius = float(np.max(np.asarray(defaults.unit_type_radiuses)))
        if dist.min() < 2 * max_radius:
            raise RuntimeError(
                f"the frozen start positions of {cfg.map} overlap (min distance {dist.min():.2f}); "
                "pick another FIXED_DRAW_SEED"
            )
    scenario = Scenario(
        unit_types=jnp.asarray(unit_types, dtype=jnp.uint8),
        num_allies=n_a,
        num_enemies=n_e,
        smacv2_position_generation=base.smacv2_position_generation,
        smacv2_unit_type_generation=base.smacv2_unit_type_generation and not cfg.fix_unit_types,
    )
    return scenario, positions


def make(cfg: EnvConfig) -> EnvAdapter:
    if cfg.map not in SMAX_MAPS:
        raise ConfigError(f"env.map: unknown SMAX map {cfg.map!r}; valid choices: {list(SMAX_MAPS)}")
    if cfg.max_steps < 1:
        raise ConfigError(f"env.max_steps: must be >= 1, got {cfg.max_steps}")
    import_jaxmarl()  # first: its import-time print()s go to stderr
    from jaxmarl.environments.smax import HeuristicEnemySMAX

    scenario, fixed_positions = _scenario_and_positions(cfg)
    time_limit = min(cfg.max_steps, SMAX_TIME_LIMIT)
    # jaxmarl's own limit is set one past ours so that it never ends an episode we would not.
    env = HeuristicEnemySMAX(scenario=scenario, max_steps=time_limit + 1)
    agents = tuple(env.agents)
    n_allies = env.num_allies
    reward_scale = jnp.float32(cfg.reward_scale)
    fixed_pos = None if fixed_positions is None else jnp.asarray(fixed_positions, dtype=jnp.float32)

    def obs_of(obs: dict) -> jax.Array:
        return stack_agents(obs, agents).astype(jnp.float32)

    def avail_of(st) -> jax.Array:
        return stack_agents(env.get_avail_actions(st), agents).astype(jnp.bool_)

    def raw_reset(key):
        obs, st = env.reset(key)
        if fixed_pos is not None:
            st = st.replace(state=st.state.replace(unit_positions=fixed_pos))
            obs = env.get_obs(st)
            obs["world_state"] = env.get_world_state(st)
        return obs, st

    def reset(key: jax.Array):
        obs, st = raw_reset(key)
        ts = initial_timestep(obs_of(obs), obs["world_state"].astype(jnp.float32), avail_of(st))
        return st, ts

    def step(key: jax.Array, st, actions: jax.Array):
        k_step, k_reset = jax.random.split(key)
        acts = {a: actions[i] for i, a in enumerate(agents)}
        obs_st, st_st, rewards, _, _ = env.step_env(k_step, st, acts)
        alive = st_st.state.unit_alive
        allies_dead = ~jnp.any(alive[:n_allies])
        enemies_dead = ~jnp.any(alive[n_allies:])
        terminated = allies_dead | enemies_dead
        truncated = ~terminated & (st_st.state.step >= time_limit)
        done = terminated | truncated
        obs_re, st_re = raw_reset(k_reset)
        next_st = select_tree(done, st_re, st_st)
        ts = TimeStep(
            obs=jnp.where(done, obs_of(obs_re), obs_of(obs_st)),
            state=jnp.where(done, obs_re["world_state"], obs_st["world_state"]).astype(jnp.float32),
            # Of the state kept: one availability computation a step, not one for each branch.
            avail=avail_of(next_st),
            first=done,
            reward=jnp.asarray(rewards[agents[0]], dtype=jnp.float32) * reward_scale,
            shaped_reward=jnp.float32(0.0),
            terminated=terminated,
            truncated=truncated,
            won=enemies_dead & ~allies_dead,
        )
        return next_st, ts

    # Dims from jaxmarl's own attributes, not by tracing reset: building stays cheap for every map
    # (the tests trace reset and check that it really returns these shapes).
    spec = EnvSpec(
        name="smax",
        num_agents=len(agents),
        obs_shape=(int(env.obs_size),),
        obs_dtype=np.float32,
        state_shape=(int(env.state_size),),
        state_dtype=np.float32,
        num_actions=int(env.action_spaces[agents[0]].n),
        max_steps=time_limit,
        obs_kind="vector",
        state_kind="vector",
    )
    return EnvAdapter(spec=spec, reset=reset, step=step)
