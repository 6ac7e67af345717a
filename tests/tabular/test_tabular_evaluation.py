import itertools

import numpy as np
import pytest
from tabular_testutils import DPOMDP, all_observation_policies, flat, naive_q, naive_value

from decadqn_core.tabular.dpomdp_parser import read_dpomdp
from decadqn_core.tabular.evaluation import evaluate, joint_value
from decadqn_core.tabular.policy import JointPolicy
from decadqn_core.tabular.projection import agent_view, best_response, project, q_values

PROBLEMS = ["dectiger", "broadcastChannel", "recycling"]


@pytest.fixture(scope="module")
def models():
    return {name: read_dpomdp(DPOMDP / f"{name}.dpomdp") for name in PROBLEMS}


def obs_act(obs_tables):
    """act(agent, observation tuple) from per-depth observation-history tables."""
    def act(i, obs):
        return int(obs_tables[i][len(obs)][flat(obs, [2] * len(obs))]) if obs else int(obs_tables[i][0][0])
    return act


def test_dectiger_h2_brute_force_optimum_and_naive_agreement(models):
    m = models["dectiger"]
    singles = list(all_observation_policies(3, 2, 2))
    assert len(singles) == 27
    best = {1.0: -np.inf, 0.9: -np.inf}
    for p0, p1 in itertools.product(singles, singles):
        policy = JointPolicy.from_observation_tables(m, [p0, p1])
        for gamma in best:
            value = joint_value(m, policy, gamma)
            best[gamma] = max(best[gamma], value)
            if gamma == 1.0:
                assert value == pytest.approx(naive_value(m, obs_act([p0, p1]), 2, gamma), abs=1e-9)
    assert best[1.0] == pytest.approx(-4.0, abs=1e-9)  # published h=2 optimum
    assert best[0.9] == pytest.approx(-3.8, abs=1e-9)


@pytest.mark.parametrize("name", PROBLEMS)
@pytest.mark.parametrize("horizon, gamma", [(1, 1.0), (3, 1.0), (3, 0.9), (4, 0.95)])
def test_random_policies_match_naive_recursion(models, name, horizon, gamma):
    m = models[name]
    rng = np.random.default_rng(7)
    for _ in range(3):
        policy = JointPolicy.random(m, horizon, rng)
        expected = naive_value(m, obs_act(policy.observation_tables()), horizon, gamma)
        full = evaluate(m, policy, gamma)
        assert full.value == pytest.approx(expected, abs=1e-9)
        assert joint_value(m, policy, gamma) == pytest.approx(expected, abs=1e-9)


def test_discount_defaults_to_the_file(models):
    m = models["recycling"]
    policy = JointPolicy.constant(m, 3, (2, 2))
    assert joint_value(m, policy) == pytest.approx(joint_value(m, policy, 0.9))
    assert joint_value(m, policy) != pytest.approx(joint_value(m, policy, 1.0))


@pytest.mark.parametrize("name", PROBLEMS)
def test_centralized_utilities_are_values_of_deviating_once(models, name):
    """U^π(∅, s, u): take joint action u at t=0 from state s, then follow π."""
    m = models[name]
    gamma = 0.9
    policy = JointPolicy.random(m, 3, np.random.default_rng(3))
    ev = evaluate(m, policy, gamma)
    u0 = ev.utilities[0].reshape(m.n_states, m.n_joint_actions)
    for ja in range(m.n_joint_actions):
        acts = m.action_components(ja)
        tables = [list(t) for t in policy.observation_tables()]
        for i in range(m.n_agents):
            tables[i][0] = np.array([acts[i]])
        deviated = JointPolicy.from_observation_tables(m, tables)
        for s in range(m.n_states):
            expected = naive_value(_with_start(m, s), obs_act(deviated.observation_tables()), 3, gamma)
            assert u0[s, ja] == pytest.approx(expected, abs=1e-9)
    # V at the policy's own action, averaged by reach, recovers J at every depth's first step
    assert float(ev.reach[0].reshape(-1) @ u0[:, ev.joint_actions[0].item()]) == pytest.approx(ev.value)
    # reach is a distribution at every depth
    for t, r in enumerate(ev.reach):
        assert r.sum() == pytest.approx(1.0) and r.shape == (2 ** t, 2 ** t, m.n_states)


def _with_start(model, state):
    from dataclasses import replace
    start = np.zeros(model.n_states)
    start[state] = 1.0
    return replace(model, initial=start)


@pytest.mark.parametrize("name", PROBLEMS)
def test_projection_matches_naive_conditional_expectation(models, name):
    m = models[name]
    gamma = 0.9
    policy = JointPolicy.random(m, 3, np.random.default_rng(11))
    for agent in range(2):
        q = project(m, policy, agent, gamma)
        q_tower = q_values(m, policy, agent_view(m, policy, agent), gamma)
        A, O = m.n_actions[agent], m.n_observations[agent]
        checked = 0
        for depth in range(3):
            np.testing.assert_allclose(q[depth], q_tower[depth], atol=1e-9, equal_nan=True)
            for index in range(len(q[depth])):
                digits, k = [], index
                for _ in range(depth):
                    digits.append(divmod(k % (A * O), O))
                    k //= A * O
                digits.reverse()
                for u in range(A):
                    expected, weight = naive_q(m, policy, agent, depth, digits, u, gamma)
                    if weight == 0:
                        assert np.isnan(q[depth][index, u])
                    else:
                        assert q[depth][index, u] == pytest.approx(expected, abs=1e-9)
                        checked += 1
        assert checked > 0


@pytest.mark.parametrize("name", PROBLEMS)
def test_projection_at_the_root_is_the_value_of_a_first_step_deviation(models, name):
    m = models[name]
    policy = JointPolicy.random(m, 4, np.random.default_rng(5))
    for agent in range(2):
        q = project(m, policy, agent, 1.0)
        assert q[0][0, policy.tables[agent][0][0]] == pytest.approx(joint_value(m, policy, 1.0), abs=1e-9)
        for u in range(m.n_actions[agent]):
            tables = list(policy.tables[agent])
            tables[0] = np.array([u])
            assert q[0][0, u] == pytest.approx(joint_value(m, policy.with_agent(agent, tables), 1.0), abs=1e-9)


def test_best_response_equals_brute_force_over_the_agents_policies(models):
    m = models["dectiger"]
    rng = np.random.default_rng(2)
    singles = list(all_observation_policies(3, 2, 2))
    for agent in range(2):
        policy = JointPolicy.random(m, 2, rng)
        others = policy.observation_tables()
        brute = -np.inf
        for mine in singles:
            tables = list(others)
            tables[agent] = mine
            brute = max(brute, joint_value(m, JointPolicy.from_observation_tables(m, tables), 1.0))
        br = best_response(m, policy, agent, 1.0)
        assert br.value == pytest.approx(brute, abs=1e-9)
        assert joint_value(m, policy.with_agent(agent, br.tables), 1.0) == pytest.approx(br.value, abs=1e-9)


@pytest.mark.parametrize("name", PROBLEMS)
def test_best_response_policy_scores_its_value_and_bounds_j(models, name):
    m = models[name]
    rng = np.random.default_rng(4)
    for _ in range(3):
        policy = JointPolicy.random(m, 4, rng)
        j = joint_value(m, policy, 1.0)
        for agent in range(2):
            br = best_response(m, policy, agent, 1.0)
            assert br.value >= j - 1e-9
            assert joint_value(m, policy.with_agent(agent, br.tables), 1.0) == pytest.approx(br.value, abs=1e-9)
