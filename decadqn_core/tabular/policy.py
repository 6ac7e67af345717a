"""Deterministic decentralized policies, tabulated over each agent's action-observation histories.

History indexing (used by every module here). Agent i's action-observation history (AOH) of
depth t is the digit string (a_0 o_1)(a_1 o_2)...(a_{t-1} o_t), oldest first, each digit
a * O_i + o in base A_i * O_i; so the child of history k after action a and observation o is
k * A_i * O_i + a * O_i + o. Observation histories use base O_i the same way.

Why AOHs rather than observation histories: for a deterministic policy the observation
history determines the AOH actually reached, so J only depends on the on-policy part. But
Theorem 1's greedy step is only a best-response procedure if it also improves the action at
histories the agent's *own* earlier actions currently avoid (a choice that looks bad only
because of what the policy does after it). A table over observation histories cannot hold
those off-policy choices; a table over AOHs can.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model import DecPOMDP


@dataclass(frozen=True, eq=False)
class JointPolicy:
    n_actions: tuple[int, ...]
    n_observations: tuple[int, ...]
    tables: tuple[tuple[np.ndarray, ...], ...]  # tables[i][t]: action at each depth-t AOH of agent i

    @property
    def horizon(self) -> int:
        return len(self.tables[0])

    @property
    def n_agents(self) -> int:
        return len(self.tables)

    @staticmethod
    def history_count(n_actions: int, n_observations: int, depth: int) -> int:
        return (n_actions * n_observations) ** depth

    @classmethod
    def random(cls, model: DecPOMDP, horizon: int, rng: np.random.Generator) -> "JointPolicy":
        _check_horizon(horizon)
        tables = tuple(
            tuple(rng.integers(a, size=cls.history_count(a, o, t)) for t in range(horizon))
            for a, o in zip(model.n_actions, model.n_observations))
        return cls(model.n_actions, model.n_observations, tables)

    @classmethod
    def constant(cls, model: DecPOMDP, horizon: int, actions) -> "JointPolicy":
        _check_horizon(horizon)
        tables = tuple(
            tuple(np.full(cls.history_count(a, o, t), act, dtype=np.int64) for t in range(horizon))
            for act, a, o in zip(actions, model.n_actions, model.n_observations))
        return cls(model.n_actions, model.n_observations, tables)

    @classmethod
    def from_observation_tables(cls, model: DecPOMDP, obs_tables) -> "JointPolicy":
        """obs_tables[i][t][h]: action after observation history h. Every AOH gets the action of
        its observation part, which is what such a policy does after any own earlier actions."""
        tables = []
        for i, per_depth in enumerate(obs_tables):
            a, o = model.n_actions[i], model.n_observations[i]
            obs_of = observation_part(a, o, len(per_depth))
            tables.append(tuple(np.asarray(per_depth[t], dtype=np.int64)[obs_of[t]] for t in range(len(per_depth))))
        return cls(model.n_actions, model.n_observations, tuple(tables))

    def with_agent(self, agent: int, tables_i) -> "JointPolicy":
        tables = list(self.tables)
        tables[agent] = tuple(tables_i)
        return JointPolicy(self.n_actions, self.n_observations, tuple(tables))

    def on_policy(self, agent: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per depth, for each observation history of `agent`: the AOH its own policy reaches
        and the action taken there."""
        a, o = self.n_actions[agent], self.n_observations[agent]
        aoh = np.zeros(1, dtype=np.int64)
        histories, actions = [], []
        for t in range(self.horizon):
            act = self.tables[agent][t][aoh]
            histories.append(aoh)
            actions.append(act)
            aoh = ((aoh * (a * o) + act * o)[:, None] + np.arange(o)).reshape(-1)
        return histories, actions

    def observation_tables(self) -> list[list[np.ndarray]]:
        """The equivalent observation-history policy (what actually gets executed)."""
        return [self.on_policy(i)[1] for i in range(self.n_agents)]

    def differs_from(self, other: "JointPolicy", agent: int) -> bool:
        return any(not np.array_equal(x, y) for x, y in zip(self.tables[agent], other.tables[agent]))

    def describe(self, model: DecPOMDP) -> str:
        """The executed (on-policy) part, one line per observation history."""
        lines = []
        for i, per_depth in enumerate(self.observation_tables()):
            lines.append(f"agent {model.agent_names[i]}:")
            for t, acts in enumerate(per_depth):
                for h, act in enumerate(acts):
                    digits = np.unravel_index(h, (model.n_observations[i],) * t) if t else ()
                    obs = ", ".join(model.observation_names[i][int(d)] for d in digits) or "(start)"
                    lines.append(f"  {obs} -> {model.action_names[i][int(act)]}")
        return "\n".join(lines)


def observation_part(n_actions: int, n_observations: int, horizon: int) -> list[np.ndarray]:
    """Per depth: the observation-history index of each AOH."""
    digit_obs = np.arange(n_actions * n_observations) % n_observations
    out = [np.zeros(1, dtype=np.int64)]
    for _ in range(1, horizon):
        out.append((out[-1][:, None] * n_observations + digit_obs[None, :]).reshape(-1))
    return out


def _check_horizon(horizon: int):
    if int(horizon) != horizon or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
