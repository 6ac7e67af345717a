"""Proposition 1, by sampling: tabular least squares on Bellman targets recovers Q_i^π.

Trajectories are drawn with agent i acting uniformly at random at every step (so every AOH
and action of agent i shows up) and the others following π_-i. Each step yields the target
y = r + γ U^π(τ', s', π(τ')) with the sampled reward r = R(s, u, s', o) (y = r at the last
step). Tabular least squares is the per-(τ_i, u_i) mean of y. Its limit is
E[y | τ_i, u_i] = E[U^π(τ, s, u) | τ_i, u_i] with u_-i = π_-i: the posterior over
(h_-i, s) given τ_i does not depend on agent i's behaviour, so it is exactly
projection.project's Q_i^π at every AOH (not only the on-policy ones).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .evaluation import resolve_discount
from .model import DecPOMDP
from .policy import JointPolicy
from .projection import agent_utilities, agent_view, on_policy_values


@dataclass(frozen=True, eq=False)
class Targets:
    depth: np.ndarray  # (N,)
    history: np.ndarray  # (N,) agent i's AOH index at that depth
    action: np.ndarray  # (N,)
    target: np.ndarray  # (N,) y


def _categorical(rng: np.random.Generator, probs: np.ndarray) -> np.ndarray:
    cdf = np.cumsum(probs, axis=-1)
    draw = rng.random(probs.shape[0])[:, None] * cdf[:, -1:]
    return np.minimum((draw >= cdf).sum(axis=-1), probs.shape[-1] - 1)


def sample_targets(model: DecPOMDP, policy: JointPolicy, agent: int, episodes: int,
                   rng: np.random.Generator, discount: float | None = None) -> Targets:
    gamma = resolve_discount(model, discount)
    n, horizon = model.n_agents, policy.horizon
    view = agent_view(model, policy, agent)
    utilities = agent_utilities(model, policy, view, gamma)
    # V_t(τ_i, h_-i, s) = U^π(τ, s, π(τ)): what the target bootstraps from
    values = [on_policy_values(u, policy.tables[agent][t], agent) for t, u in enumerate(utilities)]
    obs_tables = policy.observation_tables()
    a_i, o_i = model.n_actions[agent], model.n_observations[agent]

    state = _categorical(rng, np.broadcast_to(model.initial, (episodes, model.n_states)))
    hist = [np.zeros(episodes, dtype=np.int64) for _ in range(n)]  # AOH for agent i, obs history else
    out = {k: [] for k in ("depth", "history", "action", "target")}
    for t in range(horizon):
        acts = [rng.integers(a_i, size=episodes) if j == agent else obs_tables[j][t][hist[j]] for j in range(n)]
        joint = sum(model.action_strides[j] * acts[j] for j in range(n))
        next_state = _categorical(rng, model.transitions[joint, state])
        joint_obs = _categorical(rng, model.observations[joint, next_state])
        reward = model.rewards[joint, state, next_state, joint_obs]
        obs = np.unravel_index(joint_obs, model.n_observations)
        out["depth"].append(np.full(episodes, t))
        out["history"].append(hist[agent].copy())
        out["action"].append(acts[agent])
        hist = [hist[j] * (a_i * o_i) + acts[j] * o_i + obs[j] if j == agent
                else hist[j] * model.n_observations[j] + obs[j] for j in range(n)]
        target = reward.astype(float)
        if t + 1 < horizon:
            target = target + gamma * values[t + 1][tuple(hist) + (next_state,)]
        out["target"].append(target)
        state = next_state
    return Targets(**{k: np.concatenate(v) for k, v in out.items()})


def fit_tabular(targets: Targets, n_actions: int,
                history_counts: list[int]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Least squares over one free parameter per (τ_i, u_i) = the sample mean per cell.
    Returns per depth the (AOHs, A_i) estimates (NaN where no sample fell) and sample counts."""
    estimates, counts = [], []
    for t, size in enumerate(history_counts):
        sel = targets.depth == t
        cell = targets.history[sel] * n_actions + targets.action[sel]
        count = np.bincount(cell, minlength=size * n_actions).astype(float)
        total = np.bincount(cell, weights=targets.target[sel], minlength=size * n_actions)
        with np.errstate(invalid="ignore", divide="ignore"):
            estimates.append((total / count).reshape(size, n_actions))
        counts.append(count.reshape(size, n_actions))
    return estimates, counts
