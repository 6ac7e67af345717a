"""Shared by the tabular tests: where the problem files live, the published optima, and
independent naive evaluators (plain recursion over explicit histories, no numpy tricks)."""
from __future__ import annotations

import itertools
from pathlib import Path

from decadqn_core.tabular import problems
from decadqn_core.tabular.problems import PUBLISHED_OPTIMA as PUBLISHED  # noqa: F401 - the tests' name

# The problem files shipped as package data (decadqn_core/tabular/problems/).
DPOMDP = Path(problems.path("dectiger")).parent

PUBLISHED_DISCOUNTED_DECTIGER = {2: -3.8, 3: 3.644558}  # γ = 0.9


def components(index, sizes):
    out = []
    for size in reversed(sizes):
        out.append(index % size)
        index //= size
    return tuple(reversed(out))


def flat(parts, sizes):
    index = 0
    for p, size in zip(parts, sizes):
        index = index * size + p
    return index


def naive_value(model, act, horizon, gamma):
    """J for act(agent, own observation tuple) -> action, by recursion over every trajectory."""
    n, S = model.n_agents, model.n_states
    JO = model.n_joint_observations

    def value(t, s, hists):
        if t == horizon:
            return 0.0
        a = flat([act(i, hists[i]) for i in range(n)], model.n_actions)
        total = 0.0
        for s2 in range(S):
            pt = model.transitions[a, s, s2]
            if pt == 0:
                continue
            for jo in range(JO):
                po = model.observations[a, s2, jo]
                if po == 0:
                    continue
                o = components(jo, model.n_observations)
                nxt = tuple(hists[i] + (o[i],) for i in range(n))
                total += pt * po * (model.rewards[a, s, s2, jo] + gamma * value(t + 1, s2, nxt))
        return total

    return sum(model.initial[s] * value(0, s, ((),) * n) for s in range(S) if model.initial[s] > 0)


def naive_q(model, policy, agent, depth, aoh_digits, own_action, gamma):
    """E[return from `depth` | agent's AOH, agent takes own_action now, then everyone follows
    `policy` (agent on its AOH tables, the others on their observation histories)] by explicit
    enumeration; returns (Q, P(observations of the AOH | its actions)) or (None, 0)."""
    n, S, H = model.n_agents, model.n_states, policy.horizon
    A, O = model.n_actions[agent], model.n_observations[agent]
    obs_tables = policy.observation_tables()

    def aoh_index(digits):
        return flat([a * O + o for a, o in digits], [A * O] * len(digits))

    def other_index(j, obs):
        return flat(obs, [model.n_observations[j]] * len(obs))

    # forward over (prob, s, own AOH digits, others' obs) consistent with the prefix
    paths = [(model.initial[s], s, (), tuple(() for _ in range(n))) for s in range(S) if model.initial[s] > 0]
    for t in range(depth):
        new = []
        for p, s, digits, obs in paths:
            own = aoh_digits[t][0]
            acts = [own if j == agent else int(obs_tables[j][t][other_index(j, obs[j])]) for j in range(n)]
            a = flat(acts, model.n_actions)
            for s2 in range(S):
                for jo in range(model.n_joint_observations):
                    q = p * model.transitions[a, s, s2] * model.observations[a, s2, jo]
                    o = components(jo, model.n_observations)
                    if q == 0 or o[agent] != aoh_digits[t][1]:
                        continue
                    new.append((q, s2, digits + ((own, o[agent]),), tuple(obs[j] + (o[j],) for j in range(n))))
        paths = new
    weight = sum(p for p, *_ in paths)
    if weight == 0:
        return None, 0.0

    def to_go(t, s, digits, obs, forced):
        if t == H:
            return 0.0
        own = forced if forced is not None else int(policy.tables[agent][t][aoh_index(digits)])
        acts = [own if j == agent else int(obs_tables[j][t][other_index(j, obs[j])]) for j in range(n)]
        a = flat(acts, model.n_actions)
        total = 0.0
        for s2 in range(S):
            for jo in range(model.n_joint_observations):
                q = model.transitions[a, s, s2] * model.observations[a, s2, jo]
                if q == 0:
                    continue
                o = components(jo, model.n_observations)
                total += q * (model.rewards[a, s, s2, jo] + gamma * to_go(
                    t + 1, s2, digits + ((own, o[agent]),), tuple(obs[j] + (o[j],) for j in range(n)), None))
        return total

    q = sum(p * to_go(depth, s, digits, obs, own_action) for p, s, digits, obs in paths) / weight
    return q, weight


def all_observation_policies(n_actions, n_observations, horizon):
    """Every deterministic observation-history policy of one agent, as per-depth action lists."""
    sizes = [n_observations ** t for t in range(horizon)]
    for flat_choice in itertools.product(range(n_actions), repeat=sum(sizes)):
        out, k = [], 0
        for size in sizes:
            out.append(list(flat_choice[k:k + size]))
            k += size
        yield out
