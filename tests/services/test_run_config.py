"""The services section is validated like the rest of the config, and the numbers derived
from train: reproduce the fused trainer's schedule; the rate limiter they configure lets
actors and learner both finish (no deadlock at the end of a run), with 1 or 2 actors."""
from __future__ import annotations

import pytest
from svc_helpers import smoke_cfg

from decadqn_core import config as C
from decadqn_core.fused import FusedTrainer
from services import run_config as RC
from services.replay.rate_limiter import RateLimiter

pytestmark = pytest.mark.timeout(120)


@pytest.mark.parametrize("services, message", [
    ({"num_actorz": 2}, "unknown key services.num_actorz"),
    ({"num_actors": "two"}, "services.num_actors: expected an integer"),
    ({"num_actors": 0}, "services.num_actors: must be >= 1"),
    ({"cpus": {"learner": -1}}, "services.cpus.learner: must be >= 0"),
    ({"cpus": {"gpu": 1}}, "unknown key services.cpus.gpu"),
    ({"error_buffer_rollouts": 0.5}, "services.error_buffer_rollouts"),
    ({"replay_address": "nohost"}, "services.replay_address: expected host:port"),
    ({"samples_per_insert": 0}, "services.samples_per_insert: must be > 0"),
    ({"role_niceness": -5}, "services.role_niceness: must be in 0..19"),
    ({"role_niceness": 20}, "services.role_niceness: must be in 0..19"),
])
def test_bad_services_values_name_the_key(services, message):
    cfg = C.replace(smoke_cfg(), services=services)
    with pytest.raises(C.ConfigError, match=message.replace(".", r"\.")):
        RC.parse(cfg)


def test_buffer_too_small_for_the_first_update_is_refused():
    cfg = smoke_cfg("train.buffer_size=64", "train.learning_starts=4096")
    with pytest.raises(C.ConfigError, match="train.buffer_size"):
        RC.parse(cfg)


@pytest.mark.parametrize("overrides", [
    (), ("train.learning_starts=0",), ("train.batch_size=64", "train.learning_starts=100"),
    ("train.total_timesteps=3000",), ("train.num_epochs=4", "train.num_envs=8"),
])
def test_derived_schedule_matches_the_fused_trainer(overrides):
    cfg = smoke_cfg(*overrides)
    t = cfg.train
    fused = FusedTrainer(cfg)
    learning = [i for i in range(fused.total_iterations) if fused.learns_after(i)]
    assert RC.target_grad_steps(cfg) == len(learning) * t.num_epochs
    assert RC.total_inserts(cfg) * t.num_steps == fused.total_iterations * fused.steps_per_iteration
    if learning:
        assert RC.min_size(cfg) == (learning[0] + 1) * t.num_envs
    assert RC.samples_per_insert(cfg, RC.parse(cfg)) == t.num_epochs * t.batch_size / t.num_envs


@pytest.mark.parametrize("actors", [1, 2])
@pytest.mark.parametrize("overrides", [(), ("train.total_timesteps=40000", "train.num_epochs=4")])
def test_rate_limiter_lets_both_sides_finish(actors, overrides):
    """Greedy simulation: actors insert a rollout (num_envs sequences) whenever the limiter
    admits it and budget is left, the learner samples batches whenever admitted. Both must
    reach their ends, and the updates per inserted sequence must stay near the fused ratio."""
    cfg = smoke_cfg(*overrides)
    t, sc = cfg.train, RC.parse(cfg)
    lim = RateLimiter(RC.min_size(cfg), RC.samples_per_insert(cfg, sc), RC.error_buffer(cfg, sc))
    size = inserted = updates = 0
    total, target = RC.total_inserts(cfg), RC.target_grad_steps(cfg)
    spi = RC.samples_per_insert(cfg, sc)
    turn = 0
    while inserted < total or updates < target:
        moved = False
        for _ in range(actors):  # actors get a turn each, the learner one
            if inserted < total and lim.can_insert(t.num_envs, size):
                lim.inserts += t.num_envs
                inserted += t.num_envs
                size = min(size + t.num_envs, t.buffer_size)
                moved = True
        if updates < target and lim.can_sample(t.batch_size, size):
            lim.samples += t.batch_size
            updates += 1
            moved = True
        assert moved, f"deadlock at {inserted}/{total} inserts, {updates}/{target} updates"
        if inserted > RC.min_size(cfg):
            drift = abs((inserted - RC.min_size(cfg)) * spi - updates * t.batch_size)
            assert drift <= RC.error_buffer(cfg, sc) + t.batch_size + spi * t.num_envs * actors
        turn += 1
    assert inserted == total and updates == target


def test_the_paper_overcooked_runs_table_is_the_one_decadqn_replay_serves_for_it():
    """`decadqn replay --spec overcooked-paper` made param_version int64 while a run writes
    int32, so a run pointed at such a replay failed its preflight."""
    from svc_helpers import REPO

    from decadqn_core import presets
    from decadqn_core.envs import make_env
    from decadqn_core.update import build, critic_hidden_size
    from services.replay.spec import overcooked_paper_spec
    from services.roles.specs import table_spec

    cfg = C.load(presets.resolve(str(REPO / "configs/paper/overcooked_v2_cramped_room.yaml")))
    env = make_env(cfg.env)
    run_spec = table_spec(cfg, env.spec, critic_hidden_size(build(cfg, env.spec)))
    assert run_spec == overcooked_paper_spec(), (run_spec.to_dicts(), overcooked_paper_spec().to_dicts())
