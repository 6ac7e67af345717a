"""Faults in a real local run (Ray in this process, gRPC on 127.0.0.1, Dec-Tiger: what is
tested is the system's, and its tiny networks let a killed role compile and come back in
seconds), each a SIGKILL of the role's process:

* an actor killed mid-rollout is restarted by Ray and acts again; no partial sequence
  reaches replay (every insert holds whole rollouts; every stored sequence is complete);
* the learner killed is restarted from its latest checkpoint: the restored state is
  byte-for-byte the checkpoint's, and its counters continue from there;
* the replay service killed comes back from its checkpoint, and actors and learner
  reconnect by themselves;

and the run still completes its env steps."""
from __future__ import annotations

import json
import os
from pathlib import Path
import signal
import threading
import zipfile

import jax
import numpy as np
import pytest
import ray
from run_waits import log_tail
from run_waits import wait_for as svc_wait_for
from svc_helpers import small_cfg

from decadqn_core.curves import RunDir
from services import run_config as RC
from services.launch.driver import DistributedRun, write_run_file
from services.roles import checkpoint as ckpt
from services.roles.learner import LearnerCore

pytestmark = [pytest.mark.slow, pytest.mark.ray, pytest.mark.timeout(2400),
              pytest.mark.subprocess,  # the run's roles: Ray worker processes that import JAX and train
              # ray.init forks+execs Ray's processes from this JAX-importing process: harmless.
              pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")]


def wait_for(predicate, timeout: float, what: str, run_thread: threading.Thread, run_dir=None):
    return svc_wait_for(predicate, timeout, what, alive=run_thread.is_alive, tail=lambda: log_tail(run_dir))


def status(handle) -> dict:
    """The role's status, or {} while Ray restarts it."""
    try:
        return ray.get(handle.call.remote("status"), timeout=60)
    except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
        return {}


def jaxlib_mapped(pid: int) -> bool:
    """Whether the process has JAX's native library loaded (`import jax` maps jaxlib's .so)."""
    return "/jaxlib/" in Path(f"/proc/{pid}/maps").read_text()


def replay_info(run) -> dict:
    try:
        return ray.get(run.replay.poll.remote(), timeout=60)["status"]
    except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
        return {}


@pytest.fixture
def ray_local(shared_ray_head):
    # This process drives the run on the session's Ray (tests/ray_head.py), as a local run's
    # driver does on the Ray it starts; its roles are that cluster's workers on this machine.
    ray.init(address=shared_ray_head.gcs_address, log_to_driver=False)
    yield
    ray.shutdown()


def test_actor_learner_and_replay_crashes(tmp_path, ray_local):
    cfg = small_cfg("train.total_timesteps=30720", "train.test_interval=0", f"run.run_dir={tmp_path / 'runs'}",
                    "run.progress_bar=false", "services.learner_checkpoint_interval_s=3",
                    "services.replay_checkpoint_interval_s=3", "services.reconnect_timeout_s=240")
    t = cfg.train
    run_dir = RunDir.create(cfg, "local")
    write_run_file(run_dir, "local")
    # The run can never finish while the test works on it: the actors take no rollout past
    # `cap` until released, and each crash is made while they are held where they are
    # (freeze), so how much they run while a role restarts does not depend on machine speed.
    # Between the crashes the run is on a leash: each poll of a wait that needs it to move
    # lets the actors claim LEAD env steps past what they hold, never past `cap`. Unheld
    # there (hold at `cap`), an idle machine ran the actors to `cap` during those waits
    # (ci30), and the next phase had no budget left to observe.
    per_rollout = t.num_envs * t.num_steps
    cap = t.total_timesteps - per_rollout
    lead = 2 * per_rollout  # a rollout for each of the two actors
    run = DistributedRun(cfg, run_dir, mode="local", namespace="decadqn-faults", hold_at_env_steps=lead)
    result: dict = {}
    thread = threading.Thread(target=lambda: result.update(summary=run.train()), daemon=True)
    thread.start()

    def wait(predicate, timeout, what):
        return wait_for(predicate, timeout, what, thread, run_dir.path)

    def freeze():
        run.hold(run.claimed_env_steps())

    def leash():
        claimed = run.claimed_env_steps()
        if claimed >= cap:
            pytest.fail(f"the run claimed {claimed} env steps, its budget before the test's last check: "
                        f"raise train.total_timesteps\n{log_tail(run_dir.path)}")
        run.hold(min(claimed + lead, cap), quiet=True)

    def moving(predicate):
        """predicate, each poll of it letting the run move by one leash."""
        return lambda: (leash(), predicate())[1]

    # -- an actor --------------------------------------------------------------------
    wait(lambda: len(run.actors) == 2 and run.learner is not None and run.registry is not None, 300,
         "the roles to start")
    before = wait(moving(lambda: (s := status(run.actors[0])).get("rollouts", 0) >= 3 and s), 600, "actor0 rollouts")
    wait(moving(lambda: status(run.learner).get("grad_steps", 0) >= 4), 600, "the first updates")
    # Ray renices its workers by 15; the run's roles keep the run's own priority
    # (services.role_niceness 0), so that a busy process beside the run does not starve them.
    own = os.getpriority(os.PRIO_PROCESS, 0)
    pids = {"actor0": before["pid"], "learner": status(run.learner)["pid"], "replay": replay_info(run)["pid"]}
    niceness = {name: os.getpriority(os.PRIO_PROCESS, pid) for name, pid in pids.items()}
    assert niceness == dict.fromkeys(niceness, own), (own, niceness)
    freeze()
    os.kill(before["pid"], signal.SIGKILL)
    # Restarted, compiled and connected: waiting at the hold, like actor1.
    wait(lambda: (s := status(run.actors[0])).get("incarnation") == 2 and s.get("state") == "held", 600,
         "actor0 restarted and waiting at the hold")
    leash()
    after = wait(moving(lambda: (s := status(run.actors[0])).get("incarnation") == 2 and s["rollouts"] >= 2 and s), 600,
                 "actor0 acting again after its restart")
    assert after["pid"] != before["pid"]
    assert replay_info(run)["inserts"] % t.num_envs == 0, "an insert held part of a rollout"

    # -- the learner -----------------------------------------------------------------
    ckpt_dir = run_dir.path / "checkpoints" / "learner"
    wait(moving(lambda: ckpt.list_checkpoints(ckpt_dir)), 300, "a learner checkpoint")
    learner = wait(lambda: status(run.learner), 120, "the learner's status")
    freeze()
    os.kill(learner["pid"], signal.SIGKILL)
    latest = ckpt.list_checkpoints(ckpt_dir)[-1]  # no new one can appear: the learner is dead
    kept = tmp_path / latest.name  # the restarted learner prunes old checkpoints as it saves new ones
    kept.write_bytes(latest.read_bytes())
    back = wait(lambda: (s := status(run.learner)).get("restored") and s, 600, "the learner restored")
    leash()
    assert back["pid"] != learner["pid"] and back["restored"]["path"] == str(latest)
    saved_steps = int(latest.name.split("-")[1].split(".")[0])
    assert back["restored"]["grad_steps"] == saved_steps and back["grad_steps"] >= saved_steps
    template = LearnerCore(cfg)
    train, key, counters, _, = ckpt.load(kept, jax.device_get(template.state))
    assert back["restored"]["digest"] == ckpt.digest((train, jax.numpy.asarray(key))), \
        "the restored learner state differs from its checkpoint"
    wait(moving(lambda: status(run.learner).get("grad_steps", 0) > saved_steps + 2), 600, "updates after the restore")

    # -- the replay service ----------------------------------------------------------
    freeze()
    saved = ray.get(run.replay.checkpoint.remote(), timeout=120)
    with zipfile.ZipFile(saved) as zf:
        meta = json.loads(zf.read("meta.json"))
    info = wait(lambda: replay_info(run), 120, "the replay's status")
    os.kill(info["pid"], signal.SIGKILL)
    back = wait(lambda: (s := replay_info(run)).get("pid", info["pid"]) != info["pid"] and s, 600,
                "the replay restarted")
    assert back["restored"] is not None and back["inserts"] >= meta["inserts"]
    leash()
    grads = status(run.learner).get("grad_steps", 0)
    wait(moving(lambda: replay_info(run).get("inserts", 0) > back["inserts"] + 2 * t.num_envs), 600,
         "actors inserting into the restarted replay")
    wait(moving(lambda: status(run.learner).get("grad_steps", 0) > grads + 2), 600, "the learner sampling again")
    # The restarted replay has restored, served inserts and samples, and still holds no JAX
    # (test_layers.py checks the imports; this, the live process): the learner's does.
    assert not jaxlib_mapped(replay_info(run)["pid"]) and jaxlib_mapped(status(run.learner)["pid"])

    assert run.claimed_env_steps() <= cap, "the actors went past the hold before their release"
    run.release()
    thread.join(timeout=1200)
    assert not thread.is_alive(), "the run did not finish after its release\n" + log_tail(run_dir.path)
    s = result["summary"]
    assert s["completed"] and s["failure"] is None
    assert s["env_steps"] == t.total_timesteps
    assert s["role_starts"]["actor0"] == 2 and s["role_starts"]["learner"] == 2 and s["role_starts"]["replay"] == 2
    # Exact, whatever was killed: the killed actor's claims that never reached replay were given
    # back and run again (before: 5 rollouts lost, 8 update groups short of 113), every
    # acknowledged sequence is stored, the learner made its target.
    assert s["replay"]["inserts"] == RC.total_inserts(cfg), s["replay"]
    assert s["grad_steps"] == RC.target_grad_steps(cfg), (s["grad_steps"], log_tail(run_dir.path))
    ins = s["inserts"]
    assert ins["lost"] == 0 and ins["stored"] == RC.total_inserts(cfg), ins
    assert ins["acknowledged"] + ins["stored_unheard"] == ins["stored"], ins

    # Every stored sequence is whole: its K new steps are all real (padding exists only in
    # the burn-in overlap of an env's first rollout), its recurrent state finite.
    final = sorted((run_dir.path / "checkpoints" / "replay" / "replay").glob("ckpt-*.npz"))[-1]
    data = np.load(final)
    assert data["valid"][:, -t.num_steps:].all()
    assert np.isfinite(data["h0_agents"]).all()
