"""The finite Dec-POMDP as dense numpy arrays, with MADP's joint-index conventions."""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
import itertools

import numpy as np


@dataclass(frozen=True, eq=False)
class DecPOMDP:
    """Joint actions and joint observations are flat indices, first agent most significant
    (MADP's order). Rewards are stored as rewards: a `values: cost` file is negated on read,
    so every algorithm here maximises."""

    agent_names: tuple[str, ...]
    state_names: tuple[str, ...]
    action_names: tuple[tuple[str, ...], ...]
    observation_names: tuple[tuple[str, ...], ...]
    discount: float
    initial: np.ndarray  # (S,)
    transitions: np.ndarray  # (JA, S, S')  P(s' | s, a)
    observations: np.ndarray  # (JA, S', JO)  P(o | a, s')
    rewards: np.ndarray  # (JA, S, S', JO)  R(s, a, s', o)
    values: str = "reward"
    warnings: tuple[str, ...] = field(default=())

    @property
    def n_agents(self) -> int:
        return len(self.agent_names)

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_actions(self) -> tuple[int, ...]:
        return tuple(len(a) for a in self.action_names)

    @property
    def n_observations(self) -> tuple[int, ...]:
        return tuple(len(o) for o in self.observation_names)

    @property
    def n_joint_actions(self) -> int:
        return int(np.prod(self.n_actions))

    @property
    def n_joint_observations(self) -> int:
        return int(np.prod(self.n_observations))

    @cached_property
    def action_strides(self) -> tuple[int, ...]:
        return _strides(self.n_actions)

    def joint_action(self, actions) -> int:
        return int(sum(a * s for a, s in zip(actions, self.action_strides)))

    def joint_observation(self, observations) -> int:
        return int(sum(o * s for o, s in zip(observations, _strides(self.n_observations))))

    def action_components(self, joint: int) -> tuple[int, ...]:
        return tuple(int(x) for x in np.unravel_index(joint, self.n_actions))

    def observation_components(self, joint: int) -> tuple[int, ...]:
        return tuple(int(x) for x in np.unravel_index(joint, self.n_observations))

    @cached_property
    def dynamics(self) -> np.ndarray:
        """(JA, S, S', JO): P(s', o | s, a), the one object every history pass multiplies by."""
        return self.transitions[:, :, :, None] * self.observations[:, None, :, :]

    @cached_property
    def expected_rewards(self) -> np.ndarray:
        """(JA, S): E[R | s, a]; agents act before seeing s' and o, so this is all a value needs."""
        return np.einsum("asxo,asxo->as", self.dynamics, self.rewards)

    @cached_property
    def reward_scale(self) -> float:
        return float(max(1.0, np.abs(self.expected_rewards).max()))

    def describe(self) -> str:
        acts = "x".join(str(a) for a in self.n_actions)
        obs = "x".join(str(o) for o in self.n_observations)
        return f"{self.n_agents} agents, {self.n_states} states, actions {acts}, observations {obs}"


def _strides(sizes) -> tuple[int, ...]:
    out, acc = [], 1
    for size in reversed(sizes):
        out.append(acc)
        acc *= size
    return tuple(reversed(out))


def all_joint(sizes) -> list[tuple[int, ...]]:
    return list(itertools.product(*(range(s) for s in sizes)))
