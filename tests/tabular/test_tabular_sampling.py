"""Proposition 1: tabular least squares on sampled Bellman targets converges to the exact
projection Q_i^π = E[U^π | τ_i, u_i], at the Monte-Carlo rate."""
import numpy as np
import pytest
from tabular_testutils import DPOMDP

from decadqn_core.tabular.dpomdp_parser import read_dpomdp
from decadqn_core.tabular.policy import JointPolicy
from decadqn_core.tabular.projection import agent_view, aoh_counts, project
from decadqn_core.tabular.sampling import fit_tabular, sample_targets


def errors(model, policy, agent, episodes, seed, gamma):
    """(RMS error weighted by how often the sampler visits each (τ_i, u_i) - the L2 norm the
    regression minimises in -, max-abs error, every possible cell sampled?), over sampled cells."""
    exact = project(model, policy, agent, gamma)
    view_prob = agent_view(model, policy, agent).history_prob
    n_actions = model.n_actions[agent]
    targets = sample_targets(model, policy, agent, episodes, np.random.default_rng(seed), gamma)
    fitted, counts = fit_tabular(targets, n_actions, aoh_counts(model, agent, policy.horizon))
    sq, weight, worst, complete = 0.0, 0.0, 0.0, True
    for t, (f, e, c, p) in enumerate(zip(fitted, exact, counts, view_prob)):
        assert np.all(c[np.isnan(e)] == 0)  # cells that cannot occur are never sampled
        seen = c > 0
        complete &= bool(np.all(seen[~np.isnan(e)]))
        # agent i acts uniformly: P(τ_i, u_i) = P(observations | actions) · A^-(t+1)
        w = np.broadcast_to((p / n_actions ** (t + 1))[:, None], e.shape)[seen]
        d = (f - e)[seen]
        sq += float(np.sum(w * d ** 2))
        weight += float(np.sum(w))
        worst = max(worst, float(np.abs(d).max()))
    return np.sqrt(sq / weight), worst, complete


@pytest.mark.parametrize("name, agent, gamma", [("dectiger", 0, 0.9), ("dectiger", 1, 1.0),
                                                ("recycling", 1, 0.9), ("broadcastChannel", 0, 1.0)])
def test_least_squares_converges_to_the_exact_projection(name, agent, gamma):
    model = read_dpomdp(DPOMDP / f"{name}.dpomdp")
    policy = JointPolicy.random(model, 3, np.random.default_rng(1))
    rms_small, max_small, complete_small = errors(model, policy, agent, 2_000, seed=5, gamma=gamma)
    rms_large, max_large, complete_large = errors(model, policy, agent, 32_000, seed=6, gamma=gamma)
    # 16x the data: 1/sqrt(n) predicts 4x smaller errors
    assert rms_small / rms_large >= 2.5, (rms_small, rms_large)
    assert complete_large
    if complete_small:  # broadcastChannel has histories of probability ~1e-4: max-abs is only
        assert max_small / max_large >= 2.0, (max_small, max_large)  # meaningful once all are seen
    assert name == "broadcastChannel" or complete_small


def test_one_step_targets_average_to_the_expected_reward():
    """Horizon 1: y = r, so the fit is the sample mean of the reward given agent 0's action."""
    model = read_dpomdp(DPOMDP / "dectiger.dpomdp")
    policy = JointPolicy.random(model, 1, np.random.default_rng(0))
    exact = project(model, policy, 0, 1.0)[0]
    targets = sample_targets(model, policy, 0, 200_000, np.random.default_rng(0), 1.0)
    fitted, _ = fit_tabular(targets, 3, [1])
    # about 67k samples per action, reward spread <= 110: standard error < 0.3
    np.testing.assert_allclose(fitted[0], exact, atol=1.0)
