import numpy as np
import pytest
from tabular_testutils import DPOMDP, PUBLISHED, PUBLISHED_DISCOUNTED_DECTIGER

from decadqn_core.tabular.dapi import certify, improve, run_dapi, run_restarts
from decadqn_core.tabular.dpomdp_parser import parse_dpomdp, read_dpomdp
from decadqn_core.tabular.evaluation import joint_value
from decadqn_core.tabular.matrix_game import matrix_game
from decadqn_core.tabular.policy import JointPolicy

RESTARTS = 200
# (problem, horizon, discount): the published table is undiscounted, recycling's file says 0.9
CASES = [("dectiger", 2, 1.0), ("dectiger", 3, 1.0), ("broadcastChannel", 2, 1.0), ("broadcastChannel", 3, 1.0),
         ("broadcastChannel", 4, 1.0), ("recycling", 2, 1.0), ("recycling", 3, 1.0),
         ("dectiger", 2, 0.9), ("dectiger", 3, 0.9)]


def optimum(name, horizon, gamma):
    return PUBLISHED_DISCOUNTED_DECTIGER[horizon] if gamma == 0.9 else PUBLISHED[(name, horizon)]


@pytest.fixture(scope="module")
def models():
    return {name: read_dpomdp(DPOMDP / f"{name}.dpomdp") for name in ("dectiger", "broadcastChannel", "recycling")}


@pytest.fixture(scope="module")
def restarts(models):
    out = {case: run_restarts(models[case[0]], case[1], RESTARTS, seed=0, discount=case[2]) for case in CASES}
    out[("dectiger", 4, 1.0)] = run_restarts(models["dectiger"], 4, 50, seed=0, discount=1.0)
    return out


@pytest.mark.parametrize("case", CASES + [("dectiger", 4, 1.0)], ids=str)
def test_restarts_climb_certify_and_respect_the_published_optimum(restarts, case):
    summary = restarts[case]
    best = optimum(*case)
    for run in summary.runs:
        assert np.all(np.diff(run.values) >= -1e-9), run.values  # J never decreases
        assert run.certified, (run.value, run.best_response_values)
        assert run.value <= best + 1e-4
        assert run.steps >= 2 and run.agents[-2:] != [run.agents[-1]] * 2  # ends with every agent confirmed
    if case != ("dectiger", 4, 1.0):
        assert max(summary.values) == pytest.approx(best, abs=1e-4)


def test_recorded_certificates_match_an_independent_check(models, restarts):
    for case in [("dectiger", 3, 1.0), ("recycling", 3, 1.0)]:
        for run in restarts[case].runs[:20]:
            cert = certify(models[case[0]], run.policy, case[2])
            assert cert.certified
            assert cert.value == pytest.approx(run.value, abs=1e-9)
            np.testing.assert_allclose(cert.best_response_values, run.best_response_values, atol=1e-9)
            for agent in range(2):  # a converged policy is a fixed point of every agent's step
                assert not improve(models[case[0]], run.policy, agent, case[2]).changed


@pytest.mark.parametrize("name", ["dectiger", "broadcastChannel", "recycling"])
def test_one_greedy_step_weakly_improves_and_strictly_when_behaviour_changes(models, name):
    m = models[name]
    rng = np.random.default_rng(1)
    for _ in range(10):
        policy = JointPolicy.random(m, 3, rng)
        before = joint_value(m, policy, 1.0)
        for agent in range(2):
            step = improve(m, policy, agent, 1.0)
            assert step.value == pytest.approx(before, abs=1e-9)
            new = policy.with_agent(agent, step.tables)
            after = joint_value(m, new, 1.0)
            assert after >= before - 1e-9
            executed_changed = any(not np.array_equal(x, y) for x, y in
                                   zip(new.observation_tables()[agent], policy.observation_tables()[agent]))
            if executed_changed:
                assert after > before + 1e-9
            assert step.best_response_value >= after - 1e-9


def test_restarts_are_reproducible(models):
    a = run_restarts(models["dectiger"], 3, 5, seed=123)
    b = run_restarts(models["dectiger"], 3, 5, seed=123)
    assert a.values == b.values and [r.agents for r in a.runs] == [r.agents for r in b.runs]


# One agent with a real choice (agent 2 has one action). Moving to sB pays 5 later, but only
# with the action q there; a policy that plays p everywhere makes "q first" look worse (0)
# than "p first" (1). Greedy on Q at the on-policy histories alone would stop at J = 1.
TRAP = """\
agents: 2
discount: 1
values: reward
states: s0 sA sB
start: s0
actions:
p q
1
observations:
o
1
T: p 0 : s0 : sA : 1
T: q 0 : s0 : sB : 1
T: * : sA : s0 : 1
T: * : sB : s0 : 1
O: * :
uniform
R: p 0 : sA : * : * : 1
R: q 0 : sB : * : * : 5
"""


def test_off_policy_histories_are_improved_too_so_the_fixed_point_is_a_best_response():
    m = parse_dpomdp(TRAP)
    trap = JointPolicy.constant(m, 2, (0, 0))
    assert joint_value(m, trap) == 1.0
    assert not certify(m, trap).certified  # best response (q, then q) scores 5
    step = improve(m, trap, 0)
    assert step.changed and step.tables[0][0] == 0  # the root keeps p ...
    assert step.tables[1][1 * 1 + 0] == 1  # ... but after q the AOH (q, o) now plays q
    assert joint_value(m, trap.with_agent(0, step.tables)) == 1.0  # J unchanged by an off-policy fix
    run = run_dapi(m, 2, initial=trap, rng=np.random.default_rng(0))
    assert run.value == 5.0 and run.certified
    assert np.all(np.diff(run.values) >= 0)


def test_ties_keep_the_current_action():
    m = matrix_game([[1, 1], [1, 1]])
    policy = JointPolicy.constant(m, 1, (1, 0))
    run = run_dapi(m, 1, initial=policy, rng=np.random.default_rng(0))
    assert run.changes == 0 and run.steps == 2 and run.certified
    assert run.policy.tables[0][0][0] == 1 and run.policy.tables[1][0][0] == 0


def test_climbing_matrix_game_converges_to_its_person_by_person_optima():
    m = matrix_game([[8, -12, -12], [-12, 0, 0], [-12, 0, 6]])
    summary = run_restarts(m, 1, 60, seed=0)
    assert set(np.round(summary.values, 9)) <= {8.0, 6.0, 0.0}
    assert max(summary.values) == 8.0 and summary.certified
