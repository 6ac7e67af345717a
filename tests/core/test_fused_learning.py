"""Learning, measured: a smoke run of Dec-ADQN on OvercookedV2 cramped_room must end up well
above a random policy on the same env, in CI time."""
import jax
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core.curves import RunDir, learning_summary
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR
from decadqn_core.rollout import episode_summary, init_carry, make_rollout


def random_policy_returns(trainer: FusedTrainer, episodes_per_env: int = 4):
    """Shaped and sparse return per episode of uniform random actions (eps = 1)."""
    env, agent, cfg = trainer.env, trainer.agent, trainer.cfg
    steps = env.spec.max_steps * episodes_per_env
    rollout = jax.jit(make_rollout(env, agent, cfg, steps))
    params = trainer.learner.init(jax.random.PRNGKey(5)).params["agent"]
    carry = init_carry(env, agent, jax.random.PRNGKey(6), 16)
    _, _, stats = rollout(params, carry, 0, 1.0, jax.random.PRNGKey(7))
    s = jax.device_get(episode_summary(stats))
    return s["shaped_return_sum"] / s["episodes"], s["return_sum"] / s["episodes"]


@pytest.mark.slow
def test_dec_adqn_learns_cramped_room(tmp_path):
    cfg = C.load(CONFIG_DIR / "smoke" / "overcooked_v2_cramped_room.yaml", [f"run.run_dir={tmp_path}"])
    trainer = FusedTrainer(cfg)
    random_shaped, random_sparse = random_policy_returns(trainer)
    run = RunDir.create(cfg, "fused")
    out = trainer.train(run, progress=False)

    stats = learning_summary(out["rows"], cfg.train.total_timesteps)
    best_window, sparse, episodes = stats["best_shaped_3"], stats["sparse_second_half"], stats["episodes_second_half"]
    assert episodes > 0
    print(f"random policy: shaped {random_shaped:.2f}, sparse {random_sparse:.2f} per episode; learned: best "
          f"3-row shaped {best_window:.2f}, sparse {sparse:.2f} per episode over the second half "
          f"({episodes:.0f} episodes)")
    assert best_window > 1.5 * random_shaped
    # Deliveries (+20 each) by the learned epsilon-greedy policy, against chance deliveries.
    assert sparse > 2.0 * random_sparse and sparse >= 1.0
    # The run directory holds what a user looks at.
    assert (run.path / "config.yaml").exists() and (run.path / "summary.json").exists()
    kinds = {r["kind"] for r in run.read_curves()}
    assert kinds == {"train", "test"}
    assert out["summary"]["env_steps"] >= cfg.train.total_timesteps
    # Losses are finite throughout.
    assert all(np.isfinite(r["loss"]) for r in out["rows"] if "loss" in r)
