"""Theorem 1's premise, exactly: the fixed point of Dec-ADQN's updates for a greedy policy
(decadqn_core/tabular/fixed_point.py), the residual of learned tables against it, and the
tabular sample-based learner that runs until it gets there (sample_learner.py)."""
import numpy as np
import pytest

from decadqn_core.tabular import problems
from decadqn_core.tabular.dapi import certify, run_dapi
from decadqn_core.tabular.dpomdp_parser import read_dpomdp
from decadqn_core.tabular.evaluation import joint_value
from decadqn_core.tabular.fixed_point import exact_q, exact_u, projection_gap, residual
from decadqn_core.tabular.matrix_game import matrix_game
from decadqn_core.tabular.policy import JointPolicy
from decadqn_core.tabular.projection import project
from decadqn_core.tabular.sample_learner import TabularLearner, TabularSettings


@pytest.fixture(scope="module")
def tiger():
    return read_dpomdp(problems.path("dectiger"))


def test_exact_u_gives_the_policys_value_and_its_projection_is_theorem_1s(tiger):
    rng = np.random.default_rng(0)
    for horizon in (2, 3):
        for _ in range(3):
            pi = JointPolicy.random(tiger, horizon, rng)
            u = exact_u(tiger, pi)
            start = u[0][(0, 0)]  # (S, JA) at the empty joint history
            first = tiger.joint_action([pi.tables[j][0][0] for j in range(2)])
            assert tiger.initial @ start[:, first] == pytest.approx(joint_value(tiger, pi), abs=1e-9)
            for i in range(2):
                ours, theirs = exact_q(tiger, pi, i, 0.0, u), project(tiger, pi, i)
                for a, b in zip(ours, theirs):
                    assert np.array_equal(np.isfinite(a), np.isfinite(b))
                    np.testing.assert_allclose(a[np.isfinite(a)], b[np.isfinite(b)], atol=1e-9)


def fixed_point_tables(model, pi, eps):
    u = exact_u(model, pi)
    q = [exact_q(model, pi, i, eps, u) for i in range(model.n_agents)]
    return u, [[np.nan_to_num(x) for x in per] for per in q]


def test_the_residual_is_zero_at_dapis_fixed_points_and_positive_for_a_perturbed_q(tiger):
    for seed in range(3):
        run = run_dapi(tiger, 3, rng=np.random.default_rng(seed))
        for eps in (0.0, 0.1):
            u, q = fixed_point_tables(tiger, run.policy, eps)
            res = residual(tiger, run.policy, u, q, eps)
            assert res.max < 1e-9, (seed, eps, res)
        q[1][2][5, 1] += 0.5  # one reached cell (ε > 0 reaches every AOH and action)
        assert residual(tiger, run.policy, u, q, 0.1).q_max == pytest.approx(0.5)
        u[1][(3, 2)][1, 4] -= 2.0
        assert residual(tiger, run.policy, u, q, 0.1).u_max == pytest.approx(2.0)


def test_at_the_epsilon_floor_the_sampled_fixed_point_is_not_theorem_1s(tiger):
    # The updates sample ε-greedy others, so their Q_i projects U^π under that behaviour; the
    # gap to the theorem's projection grows with ε and vanishes at 0.
    pi = run_dapi(tiger, 3, rng=np.random.default_rng(1)).policy
    gaps = [projection_gap(tiger, pi, e) for e in (0.0, 0.05, 0.2)]
    assert gaps[0] < 1e-9 < gaps[1] < gaps[2]


CLIMB = [[11, -30, 0], [-30, 7, 6], [0, 0, 5]]


def climb_run(eps_floor, seed):
    # Steps of 1/n^0.7: a one-step game's rarely taken actions forget the early policy's
    # targets too slowly at the default 0.85 (Dec-Tiger's choice) to converge within the cap.
    s = TabularSettings(episodes_per_iter=64, updates_per_iter=256, eps_decay_episodes=5000, eps_floor=eps_floor,
                        snapshot_every=5, stable=4, tol=0.01, max_episodes=400_000, seed=seed, lr_power=0.7)
    return s, TabularLearner(matrix_game(CLIMB), 1, s).run()


def test_the_tabular_learner_reaches_a_certified_fixed_point_and_stops_there():
    # The climbing game, one step: U's fixed point is the payoff table itself. At ε = 0.05 the
    # run stops once converged, far before its cap, at a PBP joint action (the trap (1, 1), 7,
    # not the optimum 11: PBP is all Theorem 1 promises).
    s, run = climb_run(0.05, 3)
    assert run.converged and run.episodes < s.max_episodes / 2, run.snapshots[-3:]
    assert max(run.residual.u_mean, run.residual.q_mean) <= 0.01 * 41  # the stated tolerance (value scale 41)
    assert run.pbp and run.gains == pytest.approx((0.0, 0.0), abs=1e-9)
    assert certify(matrix_game(CLIMB), run.policy).certified and run.value == 7.0


def test_a_fixed_point_at_a_high_epsilon_floor_need_not_be_pbp():
    # At ε = 0.2 the updates project U under ε-greedy others: Q_0(2) = 0.8*5 + 0.2*5/3 = 4.33
    # beats Q_0(1) = 0.8*6 - 0.2*17/3 = 3.67, so (2, 2) is a fixed point of the sampled updates
    # though agent 0 gains 1 by playing 1 against agent 1's 2. Not a counterexample to
    # Theorem 1 (whose projection is under π itself), but what a run at that floor converges to.
    _, run = climb_run(0.2, 3)
    assert run.converged and run.value == 5.0 and not run.pbp
    assert max(run.gains) == pytest.approx(1.0)


def _observation_policy(model, horizon, rng):
    tables = [[rng.integers(0, a, o ** t) for t in range(horizon)]
              for a, o in zip(model.n_actions, model.n_observations)]
    return JointPolicy.from_observation_tables(model, tables), tables


def _sample_u_pi_by_observation_history(model, tables, horizon, eps, agent, n, rng):
    """Monte Carlo, independent of fixed_point.py: act ε-greedy on observation histories; at
    each step, from the true state, take the behaviour's joint action, then follow π to the
    end (a counterfactual rollout): one unbiased sample of U^π(τ, s, u). Returns per depth the
    samples' (observation history of `agent`, its action, return)."""
    N, S, JO = model.n_agents, model.n_states, model.n_joint_observations
    R = model.expected_rewards  # (JA, S)
    P = model.dynamics.reshape(model.n_joint_actions, S, S * JO)
    O = model.n_observations

    def draw(ja, s):
        cdf = np.cumsum(P[ja, s], axis=-1)
        k = (rng.random(len(s))[:, None] > cdf).sum(-1).clip(max=S * JO - 1)
        s2, jo = np.divmod(k, JO)
        return s2, np.stack([np.asarray([model.observation_components(j)[i] for j in jo]) for i in range(N)], 1)

    def joint(acts):
        return sum(model.action_strides[i] * acts[:, i] for i in range(N))

    s = rng.choice(S, size=n, p=model.initial)
    hist = np.zeros((n, N), np.int64)
    out = []
    for t in range(horizon):
        greedy = np.stack([np.asarray(tables[i][t])[hist[:, i]] for i in range(N)], 1)
        rand = np.stack([rng.integers(0, model.n_actions[i], n) for i in range(N)], 1)
        u = np.where(rng.random((n, N)) < eps, rand, greedy)
        ja = joint(u)
        g, s_c, h_c, ja_c = R[ja, s].copy(), s, hist, ja
        for k in range(t + 1, horizon):
            s_c, obs = draw(ja_c, s_c)
            h_c = h_c * np.asarray(O) + obs
            ja_c = joint(np.stack([np.asarray(tables[i][k])[h_c[:, i]] for i in range(N)], 1))
            g = g + R[ja_c, s_c]
        out.append((hist[:, agent].copy(), u[:, agent].copy(), g))
        s, obs = draw(ja, s)
        hist = hist * np.asarray(O) + obs
    return out


def test_the_observation_projection_agrees_with_monte_carlo_and_with_the_aoh_projection_at_eps_0(tiger):
    from decadqn_core.tabular.fixed_point import observation_projection, observation_residual

    rng = np.random.default_rng(3)
    horizon, eps = 3, 0.3
    pi, tables = _observation_policy(tiger, horizon, rng)
    for agent in (0, 1):
        q, w = observation_projection(tiger, pi, agent, eps)
        samples = _sample_u_pi_by_observation_history(tiger, tables, horizon, eps, agent, 60_000, rng)
        checked = 0
        for t, (hist, act, g) in enumerate(samples):
            assert w[t].sum() == pytest.approx(1.0)  # the behaviour's distribution over the cells
            for k in range(q[t].shape[0]):
                for u in range(q[t].shape[1]):
                    sel = (hist == k) & (act == u)
                    if sel.sum() < 400:
                        continue
                    se = g[sel].std() / np.sqrt(sel.sum())
                    assert abs(g[sel].mean() - q[t][k, u]) < 5 * se + 1e-6, (agent, t, k, u)
                    assert sel.mean() == pytest.approx(w[t][k, u], abs=5 * np.sqrt(w[t][k, u] / len(g)))
                    checked += 1
        assert checked >= 10
    # At ε = 0 one AOH carries each observation history: the AOH projection there.
    q0, _ = observation_projection(tiger, pi, 0, 0.0)
    aoh = exact_q(tiger, pi, 0, 0.0)
    histories, _ = pi.on_policy(0)
    for t in range(horizon):
        np.testing.assert_allclose(q0[t], aoh[t][histories[t]], atol=1e-9)
    # The residual of the exact tables is 0; a perturbed common cell shows.
    exact = [observation_projection(tiger, pi, i, eps)[0] for i in range(2)]
    learned = [[np.nan_to_num(x).copy() for x in per] for per in exact]
    assert observation_residual(tiger, pi, learned, eps).q_common < 1e-9
    learned[1][1][0, 2] += 0.7
    res = observation_residual(tiger, pi, learned, eps)
    assert res.q_common == pytest.approx(0.7) and res.q_max == pytest.approx(0.7)


def test_observation_greedy_gaps_are_zero_at_dapis_fixed_points_and_not_for_a_random_policy(tiger):
    from decadqn_core.tabular.fixed_point import observation_greedy_gaps

    rng = np.random.default_rng(4)
    for seed in range(3):
        run = run_dapi(tiger, 3, rng=np.random.default_rng(seed))
        pi = JointPolicy.from_observation_tables(tiger, run.policy.observation_tables())
        assert max(observation_greedy_gaps(tiger, pi, 0.0)) < 1e-9, seed
    pi, _ = _observation_policy(tiger, 3, rng)
    assert max(observation_greedy_gaps(tiger, pi, 0.1)) > 1.0
