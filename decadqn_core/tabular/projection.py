"""Exact projections Q_i^π(τ_i, u_i) = E[U^π(τ, s, u) | τ_i, u_i] and exact best responses.

Both live in agent i's own decision problem against fixed π_{-i}: layers over
(every AOH τ_i of agent i, the others' observation histories h_{-i}, s). The forward pass
gives P(o^i_{1:t}, h_{-i}, s | a^i_{0:t-1}, π_{-i}), the joint probability of what agent i
saw, of the rest of the history and of the state, *given* the own actions written in τ_i.
The posterior over (h_{-i}, s) given τ_i does not depend on how agent i chose those actions,
so Q_i^π is defined at every τ_i of positive probability, on-policy or not, and a sampler
with any agent-i behaviour that reaches τ_i estimates the same number (Proposition 1).

`u_{-i}` is always π_{-i}(h_{-i}); at t+1 agent i continues with its own table π_i(τ'_i).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .evaluation import resolve_discount
from .histories import expect_next, joint_action_grid, propagate
from .model import DecPOMDP
from .policy import JointPolicy


@dataclass(frozen=True, eq=False)
class AgentView:
    """Agent i's decision problem against π_{-i} (nothing here depends on π_i)."""

    agent: int
    reach: list[np.ndarray]  # [t]: (D_1, ..., D_n, S); D_i = AOHs of agent i, D_j = obs histories
    grids: list[np.ndarray]  # [t]: (A_i, D_1', ..., D_n') joint action for each own action u_i
    immediate: list[np.ndarray]  # [t]: (D_i, A_i)  Σ_{h_-i, s} reach · E[r | s, (u_i, π_-i(h_-i))]
    history_prob: list[np.ndarray]  # [t]: (D_i,)  P(o^i_{1:t} | own actions of τ_i, π_-i)


def agent_view(model: DecPOMDP, policy: JointPolicy, agent: int) -> AgentView:
    n, n_s = model.n_agents, model.n_states
    obs_tables = policy.observation_tables()
    others = [obs_tables[j] for j in range(n)]
    axes = tuple(k for k in range(n + 1) if k != agent)  # everything but agent i's axis
    reach = [model.initial.reshape((1,) * n + (n_s,))]
    grids, immediate, history_prob = [], [], []
    for t in range(policy.horizon):
        grid = joint_action_grid(model, [others[j][t] if j != agent else None for j in range(n)], free=agent)
        grids.append(grid)
        r = model.expected_rewards[grid]  # (A_i, D', S)
        immediate.append((reach[t][None] * r).sum(axis=tuple(k + 1 for k in axes)).T)
        history_prob.append(reach[t].sum(axis=axes))
        if t + 1 < policy.horizon:
            reach.append(propagate(model, reach[t], grid, free=agent))
    return AgentView(agent, reach, grids, immediate, history_prob)


def backup(view: AgentView, discount: float, pick: Callable[[int, np.ndarray], np.ndarray],
           n_actions: int, n_observations: int) -> list[np.ndarray]:
    """Backward induction on agent i's AOH tree with unnormalised values
    W_t(τ_i, u_i) = P(τ_i) Q(τ_i, u_i): the tower property E[U_t | τ_i] = E[r] + γ E[E[V_{t+1} | τ'_i] | τ_i]
    makes the children's W simply add up. pick(t, W_t) -> (D_t,) value carried to the parent
    (the policy's action for Q^π, the max for a best response)."""
    out: list[np.ndarray] = [None] * len(view.immediate)
    carried = None
    for t in reversed(range(len(view.immediate))):
        w = view.immediate[t]
        if carried is not None:
            w = w + discount * carried.reshape(-1, n_actions, n_observations).sum(axis=-1)
        out[t] = w
        carried = pick(t, w)
    return out


def normalise(view: AgentView, weighted: list[np.ndarray]) -> list[np.ndarray]:
    """W / P(τ_i), NaN where τ_i cannot occur."""
    out = []
    for w, p in zip(weighted, view.history_prob):
        with np.errstate(invalid="ignore", divide="ignore"):
            out.append(np.where(p[:, None] > 0, w / p[:, None], np.nan))
    return out


def q_values(model: DecPOMDP, policy: JointPolicy, view: AgentView, discount: float) -> list[np.ndarray]:
    """Q_i^π per depth, (D_t, A_i), at every AOH of agent i (NaN at impossible ones)."""
    table = policy.tables[view.agent]
    i = view.agent
    weighted = backup(view, discount, lambda t, w: w[np.arange(len(w)), table[t]],
                      model.n_actions[i], model.n_observations[i])
    return normalise(view, weighted)


@dataclass(frozen=True, eq=False)
class BestResponse:
    value: float  # max over π_i of J(π_i, π_-i)
    tables: tuple[np.ndarray, ...]  # one maximiser, as AOH tables of agent i


def best_response(model: DecPOMDP, policy: JointPolicy, agent: int, discount: float | None = None,
                  view: AgentView | None = None) -> BestResponse:
    gamma = resolve_discount(model, discount)
    view = agent_view(model, policy, agent) if view is None else view
    weighted = backup(view, gamma, lambda t, w: w.max(axis=1), model.n_actions[agent], model.n_observations[agent])
    tables = []
    for t, w in enumerate(weighted):
        current = policy.tables[agent][t]
        best = w.argmax(axis=1)
        keep = w[np.arange(len(w)), current] >= w.max(axis=1)
        tables.append(np.where(keep | (view.history_prob[t] <= 0), current, best))
    return BestResponse(float(weighted[0].max()), tuple(tables))


# ------------------------------------------------------------------------------------------
# The same projection, computed the way its definition reads: from U^π itself.

def agent_utilities(model: DecPOMDP, policy: JointPolicy, view: AgentView, discount: float) -> list[np.ndarray]:
    """U^π(τ_i, h_-i, s, (u_i, π_-i(h_-i))) for every AOH τ_i: per depth (A_i, D_1, ..., D_n, S).
    This is the centralized U^π restricted to histories where the others are on-policy, which
    is all that agent i's projection and Bellman targets ever touch."""
    i = view.agent
    table = policy.tables[i]
    out: list[np.ndarray] = [None] * len(view.grids)
    values_next = None
    for t in reversed(range(len(view.grids))):
        u = model.expected_rewards[view.grids[t]]  # (A_i, D', S)
        sizes = view.reach[t].shape[:-1]
        if values_next is not None:
            u = u + discount * expect_next(model, values_next, view.grids[t], sizes, free=i)
        u = np.broadcast_to(u, (u.shape[0],) + sizes + (model.n_states,))
        out[t] = u
        values_next = on_policy_values(u, table[t], i)
    return out


def on_policy_values(utilities_t: np.ndarray, table_t: np.ndarray, agent: int) -> np.ndarray:
    """V(τ, s) = U(τ, s, π_i(τ_i)) from an (A_i, D_1, ..., D_n, S) layer."""
    n = utilities_t.ndim - 2
    shape = [1] * (n + 2)
    shape[agent + 1] = -1
    index = table_t.reshape(shape)
    return np.take_along_axis(utilities_t, np.broadcast_to(index, (1,) + utilities_t.shape[1:]), axis=0)[0]


def project(model: DecPOMDP, policy: JointPolicy, agent: int, discount: float | None = None,
            view: AgentView | None = None) -> list[np.ndarray]:
    """Q_i^π(τ_i, u_i) = Σ_{h_-i, s} P(h_-i, s | τ_i) U^π(τ_i, h_-i, s, (u_i, π_-i)), per depth
    (D_t, A_i), NaN where τ_i cannot occur."""
    gamma = resolve_discount(model, discount)
    view = agent_view(model, policy, agent) if view is None else view
    n = model.n_agents
    axes = tuple(k + 1 for k in range(n + 1) if k != agent)
    utilities = agent_utilities(model, policy, view, gamma)
    weighted = [(view.reach[t][None] * u).sum(axis=axes).T for t, u in enumerate(utilities)]
    return normalise(view, weighted)


def aoh_counts(model: DecPOMDP, agent: int, horizon: int) -> list[int]:
    a, o = model.n_actions[agent], model.n_observations[agent]
    return [(a * o) ** t for t in range(horizon)]

