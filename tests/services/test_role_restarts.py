"""The driver acts on dead roles (real Ray, no JAX): a role Ray gave up on fails the run
with its last error, a crash loop fails it after the windowed restart limit, and the
registry's state survives the registry's own restart."""
from __future__ import annotations

import os
import sys
import time

import numpy as np
import pytest
import ray

from services.launch.driver import Poller, RestartWatch, RoleFailed
from services.rpc.addresses import STALE, Registry

# Ray's workers cannot import this test module: ship its classes by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

pytestmark = [pytest.mark.timeout(600), pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")]


@pytest.fixture(scope="module")
def ray_local(shared_ray_head):
    # The session's Ray (tests/ray_head.py), joined from this process: the roles below are its workers.
    ray.init(address=shared_ray_head.gcs_address, log_to_driver=False)
    yield
    ray.shutdown()


class Failing:
    def __init__(self, registry, name):
        ray.get(registry.started.remote(name))
        raise RuntimeError(f"{name}: cannot start (the error the driver must show)")

    def poll(self):
        return {"status": {}, "data": None}


class Crashing:
    """Dies with its process at every start, as a segfault or the OOM killer would."""

    def __init__(self, registry, name):
        ray.get(registry.started.remote(name))
        os._exit(1)

    def poll(self):
        return {"status": {}, "data": None}


def _poll_until_failed(poller: Poller, limit_s: float = 120) -> str:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            poller.collect()
        except RoleFailed as err:
            return str(err)
        time.sleep(0.2)
    raise AssertionError(f"{poller.name}: no RoleFailed within {limit_s}s; failures {poller.failures}, "
                         f"last error {poller.last_error!r}")


@pytest.mark.ray  # ray_local: ray.init in this process
def test_a_role_ray_will_not_restart_fails_the_run_with_its_error(ray_local):
    """Before: Poller logged the RayActorError and polled the dead actor for ever."""
    reg = ray.remote(Registry).options(namespace="restarts-a", name="reg-a").remote()
    actor = ray.remote(Failing).options(max_restarts=0).remote(reg, "learner")
    message = _poll_until_failed(Poller("learner", actor))
    assert "learner is dead" in message and "cannot start (the error the driver must show)" in message


@pytest.mark.ray
def test_a_crash_loop_fails_after_the_windowed_restart_limit(ray_local):
    """Before: max_restarts=-1 restarted it for ever and the driver never noticed."""
    reg = ray.remote(Registry).options(namespace="restarts-b", name="reg-b").remote()
    actor = ray.remote(Crashing).options(max_restarts=-1).remote(reg, "actor0")  # noqa: F841 - held, or Ray ends it
    watch = RestartWatch(limit=3, window_s=600)
    deadline = time.monotonic() + 180
    while True:
        over = watch.update(ray.get(reg.starts.remote(), timeout=60), time.monotonic())
        if over:
            break
        assert time.monotonic() < deadline, f"starts seen: {ray.get(reg.starts.remote())}"
        time.sleep(0.2)
    assert over[0][0] == "actor0" and over[0][1] > 3


def test_restarts_outside_the_window_do_not_count():
    watch = RestartWatch(limit=2, window_s=10)
    assert watch.update({"actor0": 1}, 0) == []
    assert watch.update({"actor0": 3}, 1) == []          # 2 restarts within the window: at the limit
    assert watch.update({"actor0": 4}, 5) == [("actor0", 3)]
    assert watch.update({"actor0": 4}, 12) == []          # the first two left the window
    assert RestartWatch(limit=-1, window_s=10).update({"a": 100}, 0) == []


@pytest.mark.ray
def test_a_restarted_registry_keeps_addresses_starts_and_the_budget(ray_local, tmp_path):
    path = str(tmp_path / "registry.json")
    reg = ray.remote(Registry).options(namespace="restarts-c", name="reg-c", max_restarts=-1).remote(path)
    ray.get(reg.init_claims.remote(10))
    ray.get(reg.set.remote("replay", "10.0.0.1:5000"))
    ray.get(reg.started.remote("actor0"))
    assert ray.get(reg.claim.remote(4, 100)) == 10
    pid = ray.get(reg.__ray_call__.remote(lambda self: os.getpid()))
    os.kill(pid, 9)
    deadline = time.monotonic() + 120
    while True:
        try:
            if ray.get(reg.__ray_call__.remote(lambda self: os.getpid()), timeout=30) != pid:
                break
        except ray.exceptions.RayActorError:
            pass
        assert time.monotonic() < deadline, "the registry did not come back"
        time.sleep(0.2)
    assert ray.get(reg.get.remote("replay")) == "10.0.0.1:5000"
    assert ray.get(reg.starts.remote()) == {"actor0": 1}
    assert ray.get(reg.claim.remote(4, 100)) == 14  # not "claims before replay registered its contents"


class ShutdownRole:
    """Answers the driver's shutdown calls; the call named `fail` raises (in the actor, so
    the driver gets a RayTaskError), as a role does whose peer Ray is restarting."""

    def __init__(self, fail: str | None = None, status: dict | None = None):
        self.fail, self.status, self.calls = fail, status or {}, []

    def _call(self, name: str) -> None:
        self.calls.append(name)
        if name == self.fail:
            raise ConnectionError(f"{name}: the learner is being restarted")

    def poll(self):
        self._call("poll")
        return {"status": self.status, "data": []}

    def stop(self, timeout: float = 60.0):
        self._call("stop")
        return {"status": self.status, "data": None}

    def call(self, name: str, *args):
        self._call(name)
        return {}

    def history(self) -> list[str]:
        return self.calls


@pytest.mark.ray
def test_a_role_that_raises_at_shutdown_still_lets_every_role_checkpoint_and_the_summary_be_written(
        ray_local, tmp_path):
    """A RayTaskError (the evaluator's final_test or the learner's stop raising) was none of
    the classes shutdown caught: learner and replay were not stopped or checkpointed, and no
    summary.json was written."""
    from svc_helpers import REPO

    from decadqn_core import config as C
    from decadqn_core import presets
    from decadqn_core.curves import RunDir
    from services.launch.driver import DistributedRun

    cfg = C.load(presets.resolve(str(REPO / "configs/smoke/matrix_climb.yaml")), [f"run.run_dir={tmp_path}"])
    run = DistributedRun(cfg, RunDir.create(cfg, "local"), mode="local", namespace="shutdown-test")
    remote = ray.remote(ShutdownRole)
    run.actors = [remote.remote(status={"writer_id": "w1", "acked": 6, "global_inserts": 6})]
    run.evaluator = remote.remote(fail="final_test")
    run.learner = remote.remote(fail="stop")
    run.replay = remote.remote(status={"size": 6, "inserts": 6, "samples": 0,
                                       "writers": {"w1": {"requests": 3, "sequences": 6, "highest": 3, "gaps": 0}}})
    run.pollers = {"learner": Poller("learner", run.learner)}
    summary = run.shutdown(interrupted=True, failure=None, started=time.perf_counter())
    assert "stop" in ray.get(run.replay.history.remote())  # replay stopped (and so checkpointed)
    assert ray.get(run.learner.history.remote()) == ["stop"]
    assert "final_test" in ray.get(run.evaluator.history.remote())
    assert (run.run.path / "summary.json").exists()
    assert summary["replay"] == {"size": 6, "inserts": 6, "samples": 0}
    assert {k: summary["inserts"][k] for k in ("acknowledged", "stored", "lost", "writers")} == {
        "acknowledged": 6, "stored": 6, "lost": 0, "writers": 1}


def test_a_restarted_actor_gives_back_what_it_claimed_and_replay_never_stored(tmp_path):
    """A claim is spent before its rollout runs: an actor lost with a rollout unsent (or
    unacknowledged) left the run short of its total for good."""
    state = str(tmp_path / "registry.json")
    reg = Registry(state)
    reg.init_claims(0)
    assert [reg.claim(16, 64, r) for r in ("actor0", "actor1", "actor0", "actor1")] == [0, 16, 32, 48]
    assert reg.claim(16, 64, "actor0") is None  # the budget is spent
    # actor0 is lost: replay holds 16 of the 32 it claimed; the other 16 are run again.
    assert reg.give_back("actor0", 16) == 16 and reg.claimed() == 48
    assert reg.claim(16, 64, "actor0") == 48 and reg.claim(16, 64, "actor1") is None
    # actor0's first incarnation, alive behind a partition, claims after its role started
    # again: refused (its claims went back, its writers are fenced), nothing is reserved.
    assert reg.started("actor0") == 1 and reg.started("actor0") == 2
    assert reg.claim(16, 80, "actor0", incarnation=1) == STALE and reg.claimed() == 64
    assert reg.claim(16, 80, "actor0", incarnation=2) == 64
    assert reg.give_back("actor0", 32) == 16  # back to the state the next lines start from
    again = Registry(state)  # a registry that Ray restarted reads the per-role claims back
    assert again.give_back("actor0", 32) == 0 and again.claimed() == 64
    assert again.writer_prefix("actor0") == reg.writer_prefix("actor0") != reg.writer_prefix("actor1")


def _rows_run(tmp_path):
    from svc_helpers import REPO

    from decadqn_core import config as C
    from decadqn_core import presets
    from decadqn_core.curves import RunDir
    from services.launch.driver import DistributedRun

    cfg = C.load(presets.resolve(str(REPO / "configs/smoke/matrix_climb.yaml")), [f"run.run_dir={tmp_path}"])
    return DistributedRun(cfg, RunDir.create(cfg, "local"), mode="local", namespace="rows-test")


ROLLOUT = {"env_step": 0, "episodes": 2.0, "return_sum": 10.0, "shaped_return_sum": 0.0, "won_sum": 0.0,
           "eps": 0.3, "param_version": 4}
UPDATE = {"loss": 1.0, "loss_u": 0.5, "q_mean": 2.0, "target_mean": 2.0, "grad_norm": 0.1,
          "loss_q": [0.25, 0.25], "residual": [0.1, 0.1]}


def drained(grad_steps: list[int], t0: float = 100.0) -> dict:
    """What LearnerLoop.drain() returns for updates that ended at these counts."""
    out = {k: np.asarray([v] * len(grad_steps)) for k, v in UPDATE.items()}
    out["_progress"] = np.asarray([(t0 + i, g) for i, g in enumerate(grad_steps)], dtype=np.float64)
    return out


def test_the_learners_last_updates_make_a_curve_row_without_a_rollout_pending(tmp_path):
    """The driver's _train_row returned None when no rollout was pending, so the updates the
    learner reported at its stop (after the last rollout's row) never reached the curves."""
    run = _rows_run(tmp_path)
    run.pollers = {"learner": Poller("learner", None, status={"grad_steps": 12})}
    run._pending["rollouts"].append(dict(ROLLOUT))
    first = run._train_row(128, 1.0)
    assert first["episodes"] == 2.0 and first["eps"] == 0.3 and first["grad_steps"] == 0
    run._take_learner({"grad_steps": 12}, drained([11, 12]))
    last = run._train_row(128, 0.0)
    assert last is not None, "the last updates were dropped"
    assert last["grad_steps"] == 12 and last["loss"] == 1.0 and last["episodes"] == 0.0 and last["eps"] == 0.3
    assert run._train_row(128, 0.0) is None  # nothing pending: no row


def test_a_rows_update_count_is_that_of_the_metrics_it_carries(tmp_path):
    """The learner counts a group of updates when it dispatches it and drains its metrics when
    it has run, so a poll in between says 20 updates with the metrics of 18. A row counted from
    that status claimed two updates whose loss was in the next row (ci31, a resumed local run:
    the 28672 row at 20 updates without a loss)."""
    run = _rows_run(tmp_path)
    run.pollers = {"learner": Poller("learner", None, status={"grad_steps": 18})}
    # A resumed run: rows go on from the restored count before the first update's metrics.
    run._take_learner({"grad_steps": 16, "restored": {"grad_steps": 16}}, {})
    run._pending["rollouts"].append(dict(ROLLOUT))
    assert run._train_row(128, 1.0)["grad_steps"] == 16
    run._take_learner({"grad_steps": 18, "restored": {"grad_steps": 16}}, drained([18]))
    run._pending["rollouts"].append(dict(ROLLOUT))
    row = run._train_row(256, 1.0)
    assert row["grad_steps"] == 18 and row["loss"] == 1.0
    # The next group is in flight: the status counts it, the drain has nothing yet.
    run._take_learner({"grad_steps": 20, "restored": {"grad_steps": 16}}, {})
    run.pollers["learner"].status = {"grad_steps": 20}
    run._pending["rollouts"].append(dict(ROLLOUT))
    row = run._train_row(384, 1.0)
    assert row["grad_steps"] == 18 and "loss" not in row, row
    run._take_learner({"grad_steps": 20, "restored": {"grad_steps": 16}}, drained([20]))
    run._pending["rollouts"].append(dict(ROLLOUT))
    row = run._train_row(512, 1.0)
    assert row["grad_steps"] == 20 and row["loss"] == 1.0
    # A learner restarted from an older checkpoint does not take the curve's count back.
    run._take_learner({"grad_steps": 10, "restored": {"grad_steps": 10}}, {})
    run._pending["rollouts"].append(dict(ROLLOUT))
    assert run._train_row(640, 1.0)["grad_steps"] == 20
