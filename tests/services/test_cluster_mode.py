"""Cluster mode for real: `ray start --head` on 127.0.0.1 (token authentication on, as
Ray 2.60 has it by default), `ray job submit --working-dir . -- decadqn train --mode
cluster ...` of a smoke run; the job succeeds and the run directory holds the curves.

The head is this test's own: its own temp dir and ports, and it is stopped by killing its
process group, never with `ray stop` (which would stop every Ray on the machine)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
import uuid
from pathlib import Path

import pytest

from decadqn_core import config as C
from services import run_config as RC
from svc_helpers import REPO, SMOKE, free_port, read_rows, run_dirs, train_env

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

RAY = str(Path(os.sys.executable).with_name("ray"))


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("head")
    env = train_env(tmp_path)
    env["PATH"] = f"{Path(RAY).parent}{os.pathsep}{env.get('PATH', '')}"  # `decadqn` for the job's entrypoint
    temp_dir = f"/tmp/rdq-{uuid.uuid4().hex[:8]}"  # short: Ray puts unix sockets under it
    gcs, dashboard = free_port(), free_port()
    ports = {"--port": gcs, "--dashboard-port": dashboard, "--ray-client-server-port": free_port(),
             "--dashboard-agent-listen-port": free_port(), "--dashboard-agent-grpc-port": free_port(),
             "--metrics-export-port": free_port(), "--runtime-env-agent-port": free_port(),
             "--node-manager-port": free_port(), "--object-manager-port": free_port()}
    args = [RAY, "start", "--head", "--block", "--node-ip-address=127.0.0.1", "--num-cpus=2",
            "--dashboard-host=127.0.0.1", f"--temp-dir={temp_dir}", "--include-dashboard=true",
            *[f"{k}={v}" for k, v in ports.items()]]
    proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, cwd=tmp_path)
    address = f"http://127.0.0.1:{dashboard}"
    deadline = time.monotonic() + 180
    while True:  # the dashboard's job API answers once the head is up
        r = subprocess.run([RAY, "job", "list", "--address", address], env=env, capture_output=True, text=True,
                           timeout=60)
        if r.returncode == 0:
            break
        assert proc.poll() is None, "ray start exited:\n" + proc.stdout.read()
        assert time.monotonic() < deadline, "the Ray head did not come up:\n" + r.stderr
        time.sleep(2)
    yield {"address": address, "env": env, "gcs": f"127.0.0.1:{gcs}"}
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    time.sleep(1)
    try:  # workers that outlived ray start are still in its process group
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    shutil.rmtree(temp_dir, ignore_errors=True)


def test_ray_job_submit_runs_a_smoke_run(head, tmp_path):
    runs = tmp_path / "runs"
    sets = ["train.total_timesteps=5120", "train.test_interval=2560", f"run.run_dir={runs}"]
    cmd = [RAY, "job", "submit", "--address", head["address"], "--working-dir", ".", "--",
           "decadqn", "train", "--mode", "cluster", "--config", SMOKE, *[a for s in sets for a in ("--set", s)],
           "--no-progress"]
    r = subprocess.run(cmd, cwd=REPO, env=head["env"], capture_output=True, text=True, timeout=700)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    assert "succeeded" in out, out
    (run,) = run_dirs(runs)
    assert json.loads((run / "run.json").read_text())["mode"] == "cluster"
    summary = json.loads((run / "summary.json").read_text())
    cfg = C.load(run / "config.yaml")
    assert summary["mode"] == "cluster" and summary["completed"]
    assert summary["env_steps"] == cfg.train.total_timesteps
    assert summary["grad_steps"] == RC.target_grad_steps(cfg)
    tests = read_rows(run, "test")
    assert tests[0]["env_steps"] == 0 and tests[-1]["env_steps"] == cfg.train.total_timesteps
    assert read_rows(run, "train")
    assert list((run / "checkpoints" / "learner").glob("ckpt-*.msgpack"))
    assert (run / "logs" / "learner.log").exists() and (run / "logs" / "actor1.log").exists()


def test_job_submit_without_the_token_is_refused(head, tmp_path):
    """The token is what stands between the cluster and anyone who can reach its port."""
    env = {k: v for k, v in head["env"].items() if not k.startswith("RAY_AUTH_TOKEN")}
    env["RAY_AUTH_TOKEN"] = "not-the-token"
    r = subprocess.run([RAY, "job", "list", "--address", head["address"]], env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode != 0
    assert "401" in r.stdout + r.stderr or "nauthori" in r.stdout + r.stderr or "token" in (r.stdout + r.stderr).lower()
