"""SIGTERM stops a held run as Ctrl-C does, sent the way an operator sends it: `ray job stop`
of a cluster-mode run submitted with `ray job submit` (docs/distributed.md). Ray sends the
driver SIGTERM and SIGKILLs it RAY_JOB_STOP_WAIT_TIME_S later (3 s by default, from the
job's runtime env); deploy/ray/runtime_env.yaml gives the stop the time it needs to
checkpoint every role. The run is a job on the session's Ray head (tests/ray_head.py)."""
from __future__ import annotations

import json
import os
import time
import uuid

import pytest
from ray.job_submission import JobSubmissionClient
from run_waits import log_tail, wait_for
from svc_helpers import REPO, run_dirs
import yaml

from services.launch.driver import job_stop_grace

SHIPPED_RUNTIME_ENV = REPO / "deploy" / "ray" / "runtime_env.yaml"
RAYJOB = REPO / "deploy" / "kuberay" / "rayjob.yaml"


def test_a_driver_knows_how_long_ray_job_stop_gives_it():
    job = {"RAY_JOB_CONFIG_JSON_ENV_VAR": "{}"}
    assert job_stop_grace({}) is None  # not a Ray job: a terminal, a scheduler of its own
    assert job_stop_grace(job) == 3  # Ray's default
    assert job_stop_grace({**job, "RAY_JOB_STOP_WAIT_TIME_S": "600"}) == 600
    assert job_stop_grace({**job, "RAY_JOB_STOP_WAIT_TIME_S": "ten"}) == 0


def test_the_shipped_runtime_envs_give_ray_job_stop_time_to_checkpoint():
    # Ray's 3 s default SIGKILLs a driver whose stop takes longer: a final test of a paper
    # preset, the checkpoint of a big replay buffer (the tiny run below stops in about 1-2 s).
    runtime_env = yaml.safe_load(SHIPPED_RUNTIME_ENV.read_text())
    rayjob = next(d for d in yaml.safe_load_all(RAYJOB.read_text()) if d and d.get("kind") == "RayJob")
    for env_vars in (runtime_env["env_vars"], yaml.safe_load(rayjob["spec"]["runtimeEnvYAML"])["env_vars"]):
        assert int(env_vars["RAY_JOB_STOP_WAIT_TIME_S"]) >= 300


@pytest.mark.slow
@pytest.mark.ray
@pytest.mark.subprocess  # the job's driver and the run's roles import JAX and train
@pytest.mark.timeout(1800)
def test_ray_job_stop_checkpoints_every_role_of_a_held_cluster_run(tmp_path, shared_ray_head, report):
    head = shared_ray_head
    runs = tmp_path / "runs"
    hold = 2048
    job_id = f"decadqn-sigterm-{uuid.uuid4().hex[:8]}"
    sets = [f"run.run_dir={runs}", "train.total_timesteps=200000",
            # One actor and no evaluator: the stop is the same for any number of roles, and
            # two processes fewer to import JAX and compile on 2 cores.
            "services.num_actors=1", "train.test_interval=0",
            # Ray names this node by the machine's address even when started on 127.0.0.1:
            # keep the run's services on loopback (else they need TLS).
            "services.host=127.0.0.1"]
    submitted = head.submit("decadqn", "train", "--mode", "cluster", "--config", "configs/smoke/matrix_climb.yaml",
                            *[a for s in sets for a in ("--set", s)], "--no-progress", "--hold-at-env-steps", str(hold),
                            options=("--no-wait", "--submission-id", job_id))
    assert submitted.returncode == 0, submitted.stdout + submitted.stderr

    client = JobSubmissionClient(head.dashboard)  # with the session's token, which is the head's
    job_logs = lambda: client.get_job_logs(job_id).splitlines(keepends=True)
    status = lambda: str(client.get_job_status(job_id).value)

    def driver_log() -> str:
        found = run_dirs(runs) if runs.exists() else []
        log = found[0] / "logs" / "driver.log" if found else None
        return log.read_text(errors="replace") if log is not None and log.exists() else ""

    tail = lambda: log_tail(run_dirs(runs)[0] if runs.exists() and run_dirs(runs) else None, job_logs())
    try:
        wait_for(lambda: "held at " in driver_log(), 900, f"the job's run held at {hold} env steps",
                 alive=lambda: status() in ("PENDING", "RUNNING"), tail=tail)
        started = time.monotonic()
        stopped = head.job("stop", job_id, timeout=600)  # returns once the job has stopped
        took = time.monotonic() - started
        assert stopped.returncode == 0, stopped.stdout + stopped.stderr + tail()
    finally:
        if status() in ("PENDING", "RUNNING"):
            client.stop_job(job_id)
    report(f"`ray job stop` of the held run took {took:.1f} s (Ray's default grace before SIGKILL: 3 s)")
    assert status() == "STOPPED", tail()
    (run,) = run_dirs(runs)
    # Ray reports a stopped job as STOPPED whatever its exit code: the CLI's last lines say it
    # left by the interrupted path (the one that exits 130, as after Ctrl-C).
    said_to_job = "".join(job_logs())
    # The hint is the command that works for a cluster run: a Ray job again.
    hint = f"resume with: ray job submit --runtime-env deploy/ray/runtime_env.yaml -- decadqn train --resume {run}"
    assert hint in said_to_job, said_to_job[-3000:]
    assert "train at " in said_to_job and " env steps" in said_to_job  # the job's log shows the run's rows
    assert "interrupted: " in said_to_job and "Traceback" not in said_to_job, said_to_job[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["mode"] == "cluster"
    assert summary["interrupted"] and not summary["completed"] and summary["env_steps"] <= hold
    assert summary["learner_checkpoint"] and list((run / "checkpoints" / "replay" / "replay").glob("ckpt-*.npz"))
    said = driver_log()
    assert "SIGTERM: checkpointing and stopping every role" in said, tail()
    # The shipped runtime env reached the job's supervisor (whose environment the driver has):
    # a stop longer than Ray's 3 s would not have been SIGKILLed.
    assert "`ray job stop` SIGKILLs this driver 600 s after its SIGTERM" in said, said
    assert os.path.exists(summary["learner_checkpoint"])
