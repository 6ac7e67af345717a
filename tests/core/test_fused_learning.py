"""Learning, measured, in CI time: Dec-ADQN on the demo's SMAX 3m preset must end with a
greedy test return well above the random policy's on the same test episodes, the headline
`make demo` prints. (OvercookedV2 cramped_room's learning, which takes 150k env steps, is
measured by benchmarks/smoke_learning.py and the results sweep, docs/results/.)"""
import jax
import numpy as np
import pytest
from test_all_algorithms import assert_trained

from decadqn_core import config as C
from decadqn_core.curves import RunDir
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR


@pytest.mark.slow
@pytest.mark.learning
def test_dec_adqn_learns_the_demos_smax_3m(tmp_path):
    cfg = C.load(CONFIG_DIR / "smoke" / "demo_smax_3m.yaml",
                 [f"run.run_dir={tmp_path}", "train.total_timesteps=40960", "train.test_interval=8192"])
    run = RunDir.create(cfg, "fused")
    trainer = FusedTrainer(cfg)
    before = jax.tree_util.tree_leaves(trainer.init().train.params)
    out = trainer.train(run, progress=False)
    assert_trained(trainer, out, before)
    s, tests = out["summary"], out["tests"]
    learned, rand = s["final_test_return"], s["random_test_return"]
    print("greedy test returns:", [(t["env_steps"], round(t["test_return"], 2)) for t in tests],
          f"random policy {rand:.2f}")
    # Measured at seed 0: 0.10 at the start, 5.17 at 40,960 env steps, random 1.48.
    assert tests[0]["test_return"] < rand
    assert learned > 2.0 * rand and learned > 3.0
    # SMAX test episodes start from random positions: the mean is over distinct episodes.
    assert tests[-1]["test_return_std"] > 0
    # Training episodes improve too (ε-greedy): the last rows above the first ones.
    rows = [r for r in out["rows"] if "train_return" in r]
    assert np.mean([r["train_return"] for r in rows[-3:]]) > np.mean([r["train_return"] for r in rows[:3]]) + 1.0
    assert all(np.isfinite(r["loss"]) for r in out["rows"] if "loss" in r)
    kinds = {r["kind"] for r in run.read_curves()}
    assert kinds == {"train", "test"} and (run.path / "summary.json").exists()
    assert out["summary"]["env_steps"] >= cfg.train.total_timesteps
