"""Exact finite-horizon evaluation of a deterministic joint policy: the centralized U^π.

Dynamic programming over joint observation histories (for a deterministic policy they fix
every agent's AOH): a forward pass of P(h, s) and a backward pass of
U^π(τ, s, u) = R(s, u) + γ Σ_{s', o} P(s', o | s, u) U^π(τ u o, s', π(τ u o)).
No joint policy is ever enumerated.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .histories import expect_next, joint_action_grid, propagate
from .model import DecPOMDP
from .policy import JointPolicy


@dataclass(frozen=True, eq=False)
class Evaluation:
    value: float  # J(π) = E[Σ_t γ^t r_t]
    discount: float
    reach: list[np.ndarray]  # [t]: (O_1^t, ..., O_n^t, S)  P(joint observation history, s_t)
    utilities: list[np.ndarray]  # [t]: (O_1^t, ..., O_n^t, S, JA)  U^π(τ, s, u), every joint action u
    joint_actions: list[np.ndarray]  # [t]: (O_1^t, ..., O_n^t)  π(τ) as a flat joint action


def resolve_discount(model: DecPOMDP, discount: float | None) -> float:
    gamma = model.discount if discount is None else float(discount)
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"discount must be in [0, 1], got {gamma}")
    return gamma


def joint_action_grids(model: DecPOMDP, policy: JointPolicy) -> list[np.ndarray]:
    obs_tables = policy.observation_tables()
    return [joint_action_grid(model, [obs_tables[j][t] for j in range(model.n_agents)])
            for t in range(policy.horizon)]


def evaluate(model: DecPOMDP, policy: JointPolicy, discount: float | None = None) -> Evaluation:
    gamma = resolve_discount(model, discount)
    grids = joint_action_grids(model, policy)
    n, n_s, horizon = model.n_agents, model.n_states, policy.horizon

    reach = [model.initial.reshape((1,) * n + (n_s,))]
    for t in range(horizon - 1):
        reach.append(propagate(model, reach[-1], grids[t]))

    rewards = model.expected_rewards.T  # (S, JA)
    flat = model.dynamics.reshape(model.n_joint_actions, n_s, -1)
    utilities: list[np.ndarray] = [None] * horizon
    values_next = None
    for t in reversed(range(horizon)):
        u = np.broadcast_to(rewards, grids[t].shape + rewards.shape).copy()
        if values_next is not None:
            # V_{t+1} laid out as (h, s', joint o) to contract against P(s', o | s, u) for all u
            v = _by_joint_observation(model, values_next, grids[t].shape)
            u += gamma * np.moveaxis(np.tensordot(v, flat, axes=([-1], [2])), -2, -1)
        utilities[t] = u
        values_next = np.take_along_axis(u, grids[t][..., None, None].repeat(n_s, axis=-2), axis=-1)[..., 0]
    value = float(values_next.reshape(n_s) @ model.initial)
    return Evaluation(value, gamma, reach, utilities, grids)


def joint_value(model: DecPOMDP, policy: JointPolicy, discount: float | None = None) -> float:
    """J(π) alone: the same backward pass restricted to the policy's own actions."""
    gamma = resolve_discount(model, discount)
    grids = joint_action_grids(model, policy)
    rewards = model.expected_rewards  # (JA, S)
    values = None
    for t in reversed(range(policy.horizon)):
        v = rewards[grids[t]]
        if values is not None:
            v = v + gamma * expect_next(model, values, grids[t], grids[t].shape)
        values = v
    return float(values.reshape(-1) @ model.initial)


def _by_joint_observation(model: DecPOMDP, values_next: np.ndarray, sizes) -> np.ndarray:
    n, n_s = model.n_agents, model.n_states
    split = []
    for j in range(n):
        split += [sizes[j], model.n_observations[j]]
    v = values_next.reshape(split + [n_s])
    order = [2 * j for j in range(n)] + [2 * n] + [2 * j + 1 for j in range(n)]
    v = v.transpose(order)
    return v.reshape(tuple(sizes) + (-1,))
