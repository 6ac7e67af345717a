"""Exact value of a learned neural policy on a `dpomdp` environment.

A trained agent network acts greedily on its own observation history, so on a finite
Dec-POMDP it *is* a deterministic tabular policy over observation histories. This module
runs the network (the same `AgentNetwork.apply` and masked `greedy` the trainer acts with,
shared or independent parameters, agent ids included) on every observation history of
every agent up to the horizon, tabulates its greedy actions in the tabular side's history
indexing (`decadqn_core/tabular/policy.py`: base O_i, oldest observation most significant),
and hands the table to the exact evaluator. No sampling: the value is J(π) to rounding.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core.algos.common import greedy
from decadqn_core.envs.dpomdp import encode_observations
from decadqn_core.networks.agent import AgentNetwork
from decadqn_core.tabular.evaluation import joint_value
from decadqn_core.tabular.model import DecPOMDP
from decadqn_core.tabular.policy import JointPolicy


def observation_histories(n_observations: int, depth: int) -> np.ndarray:
    """(O^depth, depth): the observations of each depth-`depth` history, oldest first, row k
    being history index k of the tabular convention."""
    if depth == 0:
        return np.zeros((1, 0), dtype=np.int64)
    return np.stack(np.unravel_index(np.arange(n_observations ** depth), (n_observations,) * depth), -1)


class GreedyTables:
    """tables[i][t][k]: agent i's greedy action after its depth-t observation history k, as
    one compiled program per (network, problem, horizon): `self(params)` the tables,
    `self.policy(params)` the JointPolicy. A benchmark reads many snapshots: compiling once
    matters.

    The recurrent network is causal, so one pass over the O_i^(h-1) longest histories (with
    the start input first) gives the action at every prefix: the depth-t history k is the
    prefix of the longest history k * O_i^(h-1-t)."""

    def __init__(self, agent: AgentNetwork, model: DecPOMDP, horizon: int):
        self.model, self.horizon = model, horizon
        num_actions = agent.module.num_actions
        leaves = [observation_histories(o, horizon - 1) for o in model.n_observations]  # (O_i^(h-1), h-1)
        b = max(len(x) for x in leaves)
        # Slot i of the batch carries agent i's longest histories (padded with its last one
        # when the agents have different observation counts), start input first: the network,
        # with its own parameters or id for slot i, sees exactly what agent i sees.
        seq = np.stack([np.concatenate([np.full((b, 1), -1), x[np.minimum(np.arange(b), len(x) - 1)]], 1)
                        for x in leaves], -1).transpose(1, 0, 2)  # (h, B, N), -1 = start
        avail = jnp.arange(num_actions)[None, :] < jnp.asarray(model.n_actions)[:, None]  # (N, A)
        obs = encode_observations(model, jnp.asarray(seq))
        first = jnp.zeros(seq.shape[:2], bool).at[0].set(True)

        def run(p):
            _, q = agent.apply(p, agent.initial_state((seq.shape[1],)), obs, first)
            return greedy(q, avail), q  # (h, B, N), (h, B, N, A)

        self._run = jax.jit(run)

    def _per_history(self, x, i: int, t: int):
        o = self.model.n_observations[i]
        return x[t, np.arange(o ** t) * o ** (self.horizon - 1 - t), i]

    def __call__(self, params) -> list[list[np.ndarray]]:
        return self.with_q(params)[0]

    def with_q(self, params) -> tuple[list[list[np.ndarray]], list[list[np.ndarray]]]:
        """(the greedy tables, q[i][t]: (O_i^t, A_i) agent i's Q-values after each depth-t
        observation history) from one pass: what the fixed-point residual reads."""
        acts, q = (np.asarray(x) for x in self._run(params))
        greedy_tables = [[self._per_history(acts, i, t).astype(np.int64) for t in range(self.horizon)]
                         for i in range(self.model.n_agents)]
        q_tables = [[self._per_history(q, i, t)[:, :a].astype(np.float64) for t in range(self.horizon)]
                    for i, a in enumerate(self.model.n_actions)]
        return greedy_tables, q_tables

    def policy(self, params) -> JointPolicy:
        return JointPolicy.from_observation_tables(self.model, self(params))


def greedy_observation_tables(agent: AgentNetwork, params, model: DecPOMDP, horizon: int) -> list[list[np.ndarray]]:
    """tables[i][t][k]: agent i's greedy action after its depth-t observation history k."""
    return GreedyTables(agent, model, horizon)(params)


def neural_policy(agent: AgentNetwork, params, model: DecPOMDP, horizon: int) -> JointPolicy:
    """The deterministic joint policy the network executes (as a JointPolicy over AOHs)."""
    return GreedyTables(agent, model, horizon).policy(params)


def exact_value(agent: AgentNetwork, params, model: DecPOMDP, horizon: int, discount: float | None = None) -> float:
    """J of the network's greedy policy, exactly (discount: the file's unless given)."""
    return joint_value(model, neural_policy(agent, params, model, horizon), discount)
