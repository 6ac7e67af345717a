"""Decentralized asymmetric policy iteration (Theorem 1), exact, plus its certificate.

One step: evaluate π exactly, project onto agent i (Q_i^π at every AOH of agent i that can
occur), and set π'_i(τ_i) ∈ argmax_u Q_i^π(τ_i, u) at all of them at once, keeping the
current action unless another is better by more than a rounding-level tolerance and keeping
it wherever τ_i cannot occur. That is one policy-improvement step in agent i's decision
problem against π_-i (a finite tree MDP over its AOHs), so J(π'_i, π_-i) ≥ J(π) and, since
a change needs a strict gain at some history, the loop cannot cycle. It stops when no
agent's step changes anything; a greedy-everywhere policy in a tree MDP is optimal there,
so the result is person-by-person optimal. The certificate checks that independently of the
greedy step: an exact best response of each agent against the others scores J.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .evaluation import joint_value, resolve_discount
from .model import DecPOMDP
from .policy import JointPolicy
from .projection import AgentView, agent_view, best_response, q_values

# Greedy changes need a gain above this times the value scale: exact ties computed along
# different summation orders differ by ~1e-16 relative, real improvements are far larger.
IMPROVEMENT_TOLERANCE = 1e-12
CERTIFICATE_TOLERANCE = 1e-9


def value_scale(model: DecPOMDP, horizon: int, discount: float) -> float:
    return model.reward_scale * sum(discount ** t for t in range(horizon))


@dataclass(frozen=True, eq=False)
class Improvement:
    agent: int
    tables: tuple[np.ndarray, ...]  # π'_i
    changed: bool
    q: list[np.ndarray]  # Q_i^π per depth, (AOHs, A_i), NaN where the AOH cannot occur
    value: float  # J(π) = Q_i^π(∅, π_i(∅))
    best_response_value: float  # max over π_i of J(π_i, π_-i)


def improve(model: DecPOMDP, policy: JointPolicy, agent: int, discount: float | None = None,
            view: AgentView | None = None) -> Improvement:
    gamma = resolve_discount(model, discount)
    view = agent_view(model, policy, agent) if view is None else view
    q = q_values(model, policy, view, gamma)
    tolerance = IMPROVEMENT_TOLERANCE * value_scale(model, policy.horizon, gamma)
    tables, changed = [], False
    for t, (q_t, current) in enumerate(zip(q, policy.tables[agent])):
        possible = view.history_prob[t] > 0
        q_safe = np.where(possible[:, None], q_t, 0.0)
        gain = q_safe.max(axis=1) - q_safe[np.arange(len(current)), current]
        switch = possible & (gain > tolerance)
        tables.append(np.where(switch, q_safe.argmax(axis=1), current))
        changed = changed or bool(switch.any())
    value = float(q[0][0, policy.tables[agent][0][0]])
    br = best_response(model, policy, agent, gamma, view=view).value
    return Improvement(agent, tuple(tables), changed, q, value, br)


@dataclass(frozen=True, eq=False)
class DapiRun:
    policy: JointPolicy
    values: list[float]  # J before the first step, then after every step
    agents: list[int]  # which agent each step improved
    changed: list[bool]
    best_response_values: tuple[float, ...]  # at the final policy, per agent
    tolerance: float = CERTIFICATE_TOLERANCE

    @property
    def value(self) -> float:
        return self.values[-1]

    @property
    def steps(self) -> int:
        return len(self.agents)

    @property
    def changes(self) -> int:
        return int(sum(self.changed))

    @property
    def gap(self) -> float:
        return max(br - self.value for br in self.best_response_values)

    @property
    def certified(self) -> bool:
        return self.gap <= self.tolerance


def run_dapi(model: DecPOMDP, horizon: int, *, discount: float | None = None,
             rng: np.random.Generator | None = None, initial: JointPolicy | None = None,
             max_steps: int = 100_000) -> DapiRun:
    """From `initial` (else a uniformly random deterministic policy), improve one agent at a
    time, chosen at random among those not yet seen to be stable since the last change."""
    gamma = resolve_discount(model, discount)
    rng = np.random.default_rng() if rng is None else rng
    policy = JointPolicy.random(model, horizon, rng) if initial is None else initial
    n = model.n_agents
    values = [joint_value(model, policy, gamma)]
    agents, changed = [], []
    stable: dict[int, float] = {}  # agent -> best-response value at the current policy
    views: dict[int, AgentView] = {}  # agent i's view depends on π_-i only
    while len(stable) < n:
        if len(agents) >= max_steps:
            raise RuntimeError(f"DAPI did not converge within {max_steps} steps")
        candidates = [i for i in range(n) if i not in stable]
        i = int(candidates[rng.integers(len(candidates))])
        if i not in views:
            views[i] = agent_view(model, policy, i)
        step = improve(model, policy, i, gamma, view=views[i])
        agents.append(i)
        changed.append(step.changed)
        if step.changed:
            policy = policy.with_agent(i, step.tables)
            values.append(joint_value(model, policy, gamma))
            stable.clear()
            views = {i: views[i]}
        else:
            values.append(values[-1])
            stable[i] = step.best_response_value
    return DapiRun(policy, values, agents, changed, tuple(stable[i] for i in range(n)))


@dataclass(frozen=True)
class Certificate:
    value: float
    best_response_values: tuple[float, ...]
    tolerance: float

    @property
    def gaps(self) -> tuple[float, ...]:
        return tuple(br - self.value for br in self.best_response_values)

    @property
    def certified(self) -> bool:
        return max(self.gaps) <= self.tolerance


def certify(model: DecPOMDP, policy: JointPolicy, discount: float | None = None,
            tolerance: float = CERTIFICATE_TOLERANCE) -> Certificate:
    """Person-by-person optimality: no agent can gain by changing its policy alone."""
    gamma = resolve_discount(model, discount)
    value = joint_value(model, policy, gamma)
    brs = tuple(best_response(model, policy, i, gamma).value for i in range(model.n_agents))
    return Certificate(value, brs, tolerance)


@dataclass(frozen=True, eq=False)
class RestartSummary:
    runs: list[DapiRun] = field(default_factory=list)

    @property
    def values(self) -> list[float]:
        return [r.value for r in self.runs]

    @property
    def best(self) -> DapiRun:
        return max(self.runs, key=lambda r: r.value)

    @property
    def certified(self) -> bool:
        return all(r.certified for r in self.runs)


def run_restarts(model: DecPOMDP, horizon: int, restarts: int, *, seed: int = 0,
                 discount: float | None = None) -> RestartSummary:
    """Each restart draws from its own child of `seed`, so restart k is reproducible alone."""
    if restarts < 1:
        raise ValueError(f"restarts must be at least 1, got {restarts}")
    children = np.random.default_rng(seed).spawn(restarts)
    return RestartSummary([run_dapi(model, horizon, discount=discount, rng=rng) for rng in children])
