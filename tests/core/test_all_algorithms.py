"""Every algorithm trains through the fused trainer on the real environments it is meant for:
finite losses, parameters that move, the exact number of updates, greedy tests on their
schedule."""
import jax
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core.fused import FusedTrainer, eval_key
from decadqn_core.presets import CONFIG_DIR

TINY = ["network.hidden=8", "network.conv_channels=2", "train.num_envs=4", "train.num_steps=8",
        "train.batch_size=4", "train.buffer_size=32", "train.learning_starts=0", "train.num_epochs=2",
        "train.total_timesteps=96", "train.test_interval=64", "train.test_episodes=2", "train.log_interval=32",
        "train.burn_in=2"]


@pytest.mark.parametrize("preset,algo", [
    ("smoke/overcooked_v2_cramped_room", "dec_adqn"),
    ("smoke/overcooked_v2_cramped_room", "iql"),
    ("smoke/overcooked_v2_cramped_room", "vdn"),
    ("smoke/overcooked_v2_cramped_room", "qmix"),
    ("smoke/overcooked_v2_cramped_room", "qplex"),
    # Dec-ADQN on SMAX 3m: the fused learning test's run makes the same checks (assert_trained).
    ("smoke/smax_3m", "qplex"),
])
@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_algorithm_trains(preset, algo):
    overrides = TINY + [f"algo.name={algo}"]
    if "smax" in preset:
        # Episode-aligned rollouts (the SMAX presets) carry no history to burn in.
        overrides += ["env.max_steps=20", "train.burn_in=0"]
    cfg = C.load(CONFIG_DIR / f"{preset}.yaml", overrides)
    trainer = FusedTrainer(cfg)
    before = jax.tree_util.tree_leaves(trainer.init().train.params)
    out = trainer.train(progress=False)
    assert_trained(trainer, out, before)


def assert_trained(trainer: FusedTrainer, out: dict, before: list) -> None:
    """What a fused run that trained must show (also checked on the learning test's run,
    tests/core/test_fused_learning.py): finite losses, moved parameters, the exact number of
    updates, and greedy tests on their schedule with the parameters of their moment."""
    cfg = trainer.cfg
    learned = [r for r in out["rows"] if "loss" in r]
    assert learned, "no update ran"
    assert all(np.isfinite(r["loss"]) and np.isfinite(r["grad_norm"]) for r in learned)
    assert len(learned[-1]["residual"]) == trainer.spec.num_agents
    after = jax.tree_util.tree_leaves(trainer.final_state.train.params)
    assert any(not np.allclose(a, b) for a, b in zip(before, after))
    assert int(trainer.final_state.train.grad_steps) == sum(
        cfg.train.num_epochs for i in range(trainer.total_iterations) if trainer.learns_after(i))
    # The greedy tests ran on their schedule (every test_interval env steps and at the end), each
    # with the parameters of its moment: the last one is the final parameters' test under the
    # protocol's key, and a win rate is a count of the test episodes won.
    t = cfg.train
    steps = [*range(0, trainer.total_iterations * trainer.steps_per_iteration, t.test_interval),
             trainer.total_iterations * trainer.steps_per_iteration]
    assert [(r["env_steps"], r["grad_steps"]) for r in out["tests"]] == [
        (n, sum(t.num_epochs for i in range(n // trainer.steps_per_iteration) if trainer.learns_after(i)))
        for n in steps]
    again = trainer.evaluate(trainer.final_state.train.params["agent"], eval_key(cfg, steps[-1]))
    assert out["tests"][-1]["test_return"] == float(again["test_return"])
    assert all((r["test_win_rate"] * t.test_episodes).is_integer() and 0 <= r["test_win_rate"] <= 1
               for r in out["tests"]), [r["test_win_rate"] for r in out["tests"]]
