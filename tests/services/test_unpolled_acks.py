"""An actor lost while it holds acknowledgements the driver has never heard: the driver's
account of inserts is built from its polls of the actors, so what replay acknowledged to an
actor after the driver's last poll of it, and before the actor died, is known only to
replay. The summary must still be exact: those sequences counted once, as stored beyond
what was heard (`stored_unheard`), none lost, none run again by the budget's give-back.

Made deterministic rather than raced: the driver (a `ray job submit` of a cluster-mode run on
the session's Ray head) is frozen with SIGSTOP, so that it cannot poll; the actor then
inserts under the test's leash, and is SIGKILLed once replay has acknowledged more to it
than it had when the driver froze."""
from __future__ import annotations

import json
import os
from pathlib import Path
import signal
import uuid

import pytest
import ray
from ray.job_submission import JobSubmissionClient
from run_waits import log_tail, wait_for
from svc_helpers import run_dirs

pytestmark = [pytest.mark.slow, pytest.mark.ray, pytest.mark.subprocess, pytest.mark.timeout(1800),
              pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")]

TOTAL, HOLD = 8192, 2048  # env steps; a rollout is 16 envs x 8 steps = 16 sequences of 8
SEQ = 16


def _pids_of(runs: Path) -> list[int]:
    """The job's driver processes: the `decadqn train` ones whose command line names this
    test's run directory."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [w.decode(errors="replace") for w in cmd]
        if "train" in words and any(str(runs) in w for w in words):
            out.append(int(entry.name))
    return out


def test_an_actor_lost_with_acknowledgements_the_driver_never_heard_is_counted_exactly(
        tmp_path, shared_ray_head, report):
    head = shared_ray_head
    runs = tmp_path / "runs"
    job_id = f"decadqn-unpolled-{uuid.uuid4().hex[:8]}"
    sets = [f"run.run_dir={runs}", f"train.total_timesteps={TOTAL}", "train.test_interval=0",
            "services.host=127.0.0.1", "services.num_actors=2",
            "services.replay_checkpoint_interval_s=2"]
    submitted = head.submit("decadqn", "train", "--mode", "cluster", "--config", "configs/smoke/matrix_climb.yaml",
                            *[a for s in sets for a in ("--set", s)], "--no-progress", "--hold-at-env-steps", str(HOLD),
                            options=("--no-wait", "--submission-id", job_id))
    assert submitted.returncode == 0, submitted.stdout + submitted.stderr
    client = JobSubmissionClient(head.dashboard)
    status = lambda: str(client.get_job_status(job_id).value)
    running = lambda: status() in ("PENDING", "RUNNING")
    tail = lambda: log_tail(run_dirs(runs)[0] if runs.exists() and run_dirs(runs) else None,
                            client.get_job_logs(job_id).splitlines(keepends=True))

    def driver_log() -> str:
        found = run_dirs(runs) if runs.exists() else []
        log = found[0] / "logs" / "driver.log" if found else None
        return log.read_text(errors="replace") if log is not None and log.exists() else ""

    frozen: list[int] = []
    ray.init(address=head.gcs_address, log_to_driver=False)
    try:
        wait_for(lambda: "held at " in driver_log(), 900, f"the run held at {HOLD} env steps", alive=running,
                 tail=tail)
        (run,) = run_dirs(runs)
        namespace = f"decadqn-{run.name}"
        registry = ray.get_actor("decadqn-registry", namespace=namespace)
        actor0 = ray.get_actor("actor0", namespace=namespace)
        replay = ray.get_actor("replay", namespace=namespace)
        actor_status = lambda: ray.get(actor0.call.remote("status"), timeout=60)
        # At the hold every claimed rollout is inserted and acknowledged: the driver's polls
        # (every second) have heard all of it. From here on it hears nothing.
        wait_for(lambda: ray.get(replay.poll.remote(), timeout=60)["status"]["inserts"]
                 == ray.get(registry.claimed.remote(), timeout=60), 300,
                 "replay to hold every claimed sequence", alive=running, tail=tail)
        frozen = _pids_of(runs)
        assert frozen, f"no driver process names {runs}"
        before = actor_status()
        for pid in frozen:
            os.kill(pid, signal.SIGSTOP)

        # A rollout at a time, until replay has acknowledged more to actor0 than the driver heard.
        def acked_more() -> dict | None:
            now = actor_status()
            if now["acked"] > before["acked"]:
                return now
            claimed = ray.get(registry.claimed.remote(), timeout=60)
            ray.get(registry.hold.remote(claimed + SEQ), timeout=60)
            return None

        at_kill = wait_for(acked_more, 300, "actor0 acknowledged past what the frozen driver heard",
                           alive=running, tail=tail)
        ray.get(registry.hold.remote(ray.get(registry.claimed.remote(), timeout=60)), timeout=60)
        os.kill(at_kill["pid"], signal.SIGKILL)
        unheard = at_kill["acked"] - before["acked"]
        report(f"driver frozen at actor0's {before['acked']} acknowledged sequences; actor0 SIGKILLed at "
               f"{at_kill['acked']} ({unheard} never heard)")
        for pid in frozen:
            os.kill(pid, signal.SIGCONT)
        frozen = []
        ray.get(registry.hold.remote(None), timeout=60)
        wait_for(lambda: not running(), 900, "the job to finish", tail=tail)
    finally:
        for pid in frozen:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        ray.shutdown()
        if running():
            client.stop_job(job_id)
    assert status() == "SUCCEEDED", tail()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["completed"] and summary["failure"] is None, summary
    assert summary["env_steps"] == TOTAL and summary["role_starts"]["actor0"] == 2, summary
    ins = summary["inserts"]
    old = ins["per_writer"][before["writer_id"]]
    report(f"actor0's first writer: {old}; run: { {k: v for k, v in ins.items() if k != 'per_writer'}}")
    # What the driver heard of the lost writer is at most what it had when it froze; replay
    # stored what it acknowledged since, counted apart, once.
    assert old["acknowledged"] <= before["acked"] and old["stored"] >= at_kill["acked"], old
    assert old["stored_unheard"] == old["stored"] - old["acknowledged"] >= unheard > 0, old
    assert old["lost"] == 0 and old["gaps"] == 0, old
    # The budget gave back only what replay did not hold: the run stored exactly its total,
    # nothing twice, nothing acknowledged missing.
    assert ins["stored"] == TOTAL // 8 and ins["lost"] == 0, ins
    assert ins["acknowledged"] + ins["stored_unheard"] == ins["stored"], ins
    assert summary["replay"]["inserts"] == TOTAL // 8, summary["replay"]
