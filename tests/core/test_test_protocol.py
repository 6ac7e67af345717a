"""The test protocol a result is read by: the greedy test's spread, the ε-test beside it, and
the random policy's value under the same episodes, checked on the climbing game where each
of them is known exactly."""
import json

import jax
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core.acting import select_actions
from decadqn_core.curves import RunDir
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR
from decadqn_core.rollout import init_carry
from services.observe.run_plot import finish

PAYOFF = np.array([[11, -30, 0], [-30, 7, 6], [0, 0, 5]], float)


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_greedy_eps_and_random_tests_on_the_climbing_game(tmp_path):
    n, eps = 4096, 0.5
    cfg = C.load(CONFIG_DIR / "smoke" / "matrix_climb.yaml",
                 [f"run.run_dir={tmp_path}", "train.total_timesteps=1024", "train.test_interval=1024",
                  f"train.test_episodes={n}", f"train.test_eps={eps}", "train.log_interval=512"])
    run = RunDir.create(cfg, "fused")
    trainer = FusedTrainer(cfg)
    out = trainer.train(run, progress=False)
    final, s = out["tests"][-1], out["summary"]

    # One step, a deterministic greedy joint action: every test env plays the same episode,
    # the one of the argmax of each agent's Q_i under the final parameters (read here, from
    # the start every episode has), and its return is that joint action's payoff.
    assert final["test_return_std"] == 0.0
    carry = init_carry(trainer.env, trainer.agent, jax.random.PRNGKey(0), 1)
    _, greedy = select_actions(trainer.agent, trainer.final_state.train.params["agent"], carry.h, carry.ts.obs,
                               carry.ts.first, carry.ts.avail, 0.0, jax.random.PRNGKey(1))
    u0, u1 = (int(u) for u in np.asarray(greedy)[0])
    assert final["test_return"] == PAYOFF[u0, u1], (final["test_return"], (u0, u1))
    # The random policy's value is the table's mean (-31/9), within 4 standard errors.
    se = PAYOFF.std() / np.sqrt(n)
    assert abs(s["random_test_return"] - PAYOFF.mean()) < 4 * se, (s["random_test_return"], PAYOFF.mean())
    assert s["random_test_return_std"] > 10
    # At ε each agent keeps its greedy action with probability 1 - ε + ε/3.
    keep = 1 - eps + eps / 3
    p0 = np.full(3, (1 - keep) / 2)
    p0[u0] = keep
    p1 = np.full(3, (1 - keep) / 2)
    p1[u1] = keep
    expected = p0 @ PAYOFF @ p1
    got = final["test_eps_return"]
    assert abs(got - expected) < 4 * PAYOFF.std() / np.sqrt(n), (got, expected)
    assert s["final_test_eps_return"] == final["test_eps_return"] and s["test_eps"] == eps

    # What `decadqn train` ends with: the learned result beside the random one, and a plot.
    lines = finish(run.path, json.loads((run.path / "summary.json").read_text()), smax=False)
    assert lines[0].startswith(f"final greedy test return {final['test_return']:.3g}")
    assert "ε-greedy test (ε=0.5)" in lines[0] and "random policy: return" in lines[0]
    png = run.path / "curves.png"
    assert lines[1] == f"plot: {png}" and png.stat().st_size > 10_000


def test_eps_outside_the_unit_interval_is_refused():
    import pytest

    with pytest.raises(C.ConfigError, match="train.test_eps"):
        C.load(CONFIG_DIR / "smoke" / "matrix_climb.yaml", ["train.test_eps=1.5"])


def test_every_mode_writes_the_same_final_test_fields():
    """The fused trainer and the distributed driver assembled them apart (and the fused one
    left out the shaped return): one function now."""
    from decadqn_core.rollout import final_test_summary

    last = {"test_return": 3.0, "test_win_rate": 0.5, "test_shaped_return": 4.0, "test_eps_return": 2.0}
    out = final_test_summary(last, {"random_test_return": 1.0}, 0.05)
    assert out == {"final_test_return": 3.0, "final_test_win_rate": 0.5, "final_test_shaped_return": 4.0,
                   "final_test_eps_return": 2.0, "test_eps": 0.05, "random_test_return": 1.0}
    assert final_test_summary(None, {}, 0.0) == {"final_test_return": None, "final_test_win_rate": None,
                                                 "final_test_shaped_return": None}
