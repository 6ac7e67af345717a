"""Any finite Dec-POMDP in MADP's `.dpomdp` format as a JAX environment.

The problem is read by the tabular side's parser (`decadqn_core/tabular/`), so the JAX
episodes and the exact evaluator see the same `DecPOMDP`: the hidden state is drawn from
the initial belief, then from P(s' | s, a); the joint observation from P(o | a, s') (MADP
gives a joint distribution), each agent receiving its own component; the team reward is
the table's R(s, a, s', o) (its expectation over s', o is the R(s, a) of the exact model).
Every episode lasts exactly `env.horizon` steps, the finite horizon of the tabular model.

obs: each agent's own last observation, one-hot over max_i O_i + 1 slots; the last slot is
"start", the t = 0 input before any observation. state (U and the mixers): the one-hot
hidden state, with a one-hot of the time step appended under `env.state_time`. All
actions are available (an agent with fewer actions than the largest set has the surplus
masked out). The tables are jnp arrays and `step` is pure, so it vmaps like the others.
"""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core.config import ConfigError, EnvConfig
from decadqn_core.envs.base import EnvAdapter, EnvSpec, TimeStep, initial_timestep
from decadqn_core.tabular import problems
from decadqn_core.tabular.errors import ProblemFileError
from decadqn_core.tabular.model import DecPOMDP


def load_model(problem: str) -> DecPOMDP:
    """The DecPOMDP of `env.problem`: a shipped problem's name or a `.dpomdp` path."""
    from decadqn_core.tabular.cli import load_problem

    path = Path(problem)
    if not path.exists() and problem not in problems.names() and path.stem not in problems.names():
        raise ConfigError(f"env.problem: {problem!r} is neither a file nor a shipped problem; "
                          f"valid choices: {problems.names()} or a path to a .dpomdp file")
    try:
        model, is_matrix = load_problem(problem)
    except (ProblemFileError, OSError) as exc:
        raise ConfigError(f"env.problem: cannot read {problem!r}: {exc}") from exc
    if is_matrix:
        raise ConfigError(f"env.problem: {problem!r} is a matrix game; use env.name: matrix_game for it")
    return model


def obs_size(model: DecPOMDP) -> int:
    """Width of an agent's observation vector: max_i O_i slots and the start slot."""
    return max(model.n_observations) + 1


def encode_observations(model: DecPOMDP, observations) -> jax.Array:
    """observations [..., N] int (each agent's own index; -1 = start) -> [..., N, obs_size]."""
    start = obs_size(model) - 1
    observations = jnp.asarray(observations)
    return jax.nn.one_hot(jnp.where(observations < 0, start, observations), obs_size(model), dtype=jnp.float32)


def sampling_cdf(probs: np.ndarray) -> np.ndarray:
    """Cumulative distributions along the last axis (float32) for `draw`: normalised in
    float64, and exactly 1 from the last possible outcome on, so that rounding can never
    pick an outcome of probability 0."""
    probs = np.asarray(probs, np.float64)
    cdf = np.cumsum(probs, -1) / probs.sum(-1, keepdims=True)
    last = probs.shape[-1] - 1 - np.argmax((probs > 0)[..., ::-1], -1)
    cdf[np.arange(probs.shape[-1]) >= last[..., None]] = 1.0
    return cdf.astype(np.float32)


def draw(cdf: jax.Array, u: jax.Array) -> jax.Array:
    """The outcome j with cdf[j-1] <= u < cdf[j], for u uniform in [0, 1)."""
    return jnp.sum(cdf <= u).astype(jnp.int32)


def make(cfg: EnvConfig) -> EnvAdapter:
    model = load_model(cfg.problem)
    horizon = int(cfg.horizon)
    if horizon < 1:
        raise ConfigError(f"env.horizon: must be >= 1, got {cfg.horizon}")
    n, n_s = model.n_agents, model.n_states
    num_actions = max(model.n_actions)
    state_dim = n_s + (horizon if cfg.state_time else 0)
    spec = EnvSpec(
        name="dpomdp", num_agents=n, obs_shape=(obs_size(model),), obs_dtype=np.float32,
        state_shape=(state_dim,), state_dtype=np.float32, num_actions=num_actions, max_steps=horizon,
        obs_kind="vector", state_kind="vector",
    )
    avail_np = np.zeros((n, num_actions), dtype=bool)
    for i, a in enumerate(model.n_actions):
        avail_np[i, :a] = True
    avail = jnp.asarray(avail_np)
    initial_cdf = jnp.asarray(sampling_cdf(model.initial))  # (S,)
    trans_cdf = jnp.asarray(sampling_cdf(model.transitions))  # (JA, S, S')
    obs_cdf = jnp.asarray(sampling_cdf(model.observations))  # (JA, S', JO)
    # env.reward_scale: a problem's rewards in units a tanh-bounded GRU can fit (Dec-Tiger's
    # are +-100: unscaled, the agents' GRUs saturated and their Q stopped depending on the
    # observations, docs/results/theorem1). Exact values stay in the problem's own units.
    rewards = jnp.asarray(model.rewards, jnp.float32) * jnp.float32(cfg.reward_scale)  # (JA, S, S', JO)
    obs_parts = jnp.asarray([model.observation_components(o) for o in range(model.n_joint_observations)],
                            jnp.int32)  # (JO, N)
    strides = jnp.asarray(model.action_strides, jnp.int32)
    max_action = jnp.asarray(model.n_actions, jnp.int32) - 1
    start_obs = encode_observations(model, -jnp.ones((n,), jnp.int32))

    def global_state(s, t):
        x = jax.nn.one_hot(s, n_s, dtype=jnp.float32)
        if cfg.state_time:
            x = jnp.concatenate([x, jax.nn.one_hot(t, horizon, dtype=jnp.float32)])
        return x

    def first_step(u):
        s, t = draw(initial_cdf, u), jnp.int32(0)
        return (s, t), initial_timestep(start_obs, global_state(s, t), avail)

    def reset(key: jax.Array):
        return first_step(jax.random.uniform(key))

    def step(key: jax.Array, env_state, actions: jax.Array):
        s, t = env_state
        # An unavailable action is clipped to the agent's last one; callers respect `avail`.
        actions = jnp.clip(jnp.asarray(actions, jnp.int32), 0, max_action)
        joint = jnp.sum(actions * strides)
        # One uniform draw per random choice (inverse CDF): a third of the random-number code
        # of split + categorical, which is most of what compiling a rollout costs on CPU.
        u = jax.random.uniform(key, (3,))
        s_next = draw(trans_cdf[joint, s], u[0])
        o = draw(obs_cdf[joint, s_next], u[1])
        reward = rewards[joint, s, s_next, o]
        done = t + 1 >= horizon
        (s0, t0), first_ts = first_step(u[2])
        s_new = jnp.where(done, s0, s_next)
        t_new = jnp.where(done, t0, t + 1)
        obs = jnp.where(done, first_ts.obs, encode_observations(model, obs_parts[o]))
        ts = TimeStep(
            obs=obs, state=global_state(s_new, t_new), avail=avail, first=done, reward=reward,
            shaped_reward=jnp.float32(0.0),
            # The horizon is part of the problem: nothing follows it, so the last step's target
            # is its reward alone (a truncated step would carry no TD target at all).
            terminated=done, truncated=jnp.bool_(False), won=jnp.bool_(False),
        )
        return (s_new, t_new), ts

    return EnvAdapter(spec=spec, reset=reset, step=step)
