"""Cluster mode for real: `ray start --head` on 127.0.0.1 (token authentication on, as
Ray 2.60 has it by default), `ray job submit --working-dir . -- decadqn train --mode
cluster ...` of a smoke run; the job succeeds and the run directory holds the curves.

The head is this test's own: its own temp dir and ports, and it is stopped by killing its
process group, never with `ray stop` (which would stop every Ray on the machine)."""
from __future__ import annotations

import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import time
import uuid

import pytest
from svc_helpers import REPO, SMALL, free_port, read_rows, run_dirs, train_env

from decadqn_core import config as C
from services import run_config as RC

# A safety net, not a speed check (the head fixture's start counts in the first test's time).
# Where network namespaces can be made (root), test_multihost.py runs the same and more on
# three hosts; this single-host version is for the machines where it cannot.
pytestmark = [pytest.mark.slow, pytest.mark.ray, pytest.mark.timeout(2400),
              pytest.mark.skipif(os.geteuid() == 0 and shutil.which("ip") is not None,
                                 reason="covered by test_multihost.py (three netns hosts) on this machine")]

RAY = str(Path(os.sys.executable).with_name("ray"))
# Limits for what will happen: generous, each wait returns as soon as it has happened, and a
# loaded machine may take many times longer than an idle one.
HEAD_UP_S, CLI_S, RUN_S = 300, 120, 1500


def tail(text: str, lines: int = 60) -> str:
    return "\n".join(text.splitlines()[-lines:])


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("head")
    env = train_env(tmp_path)
    env["PATH"] = f"{Path(RAY).parent}{os.pathsep}{env.get('PATH', '')}"  # `decadqn` for the job's entrypoint
    temp_dir = f"/tmp/rdq-{uuid.uuid4().hex[:8]}"  # short: Ray puts unix sockets under it
    # Nine distinct ports, which ray start needs: free_port() can repeat one where it falls back to the kernel.
    free: list[int] = []
    while len(free) < 9:
        port = free_port()
        if port not in free:
            free.append(port)
    gcs, dashboard = free[0], free[1]
    ports = dict(zip(["--port", "--dashboard-port", "--ray-client-server-port", "--dashboard-agent-listen-port",
                      "--dashboard-agent-grpc-port", "--metrics-export-port", "--runtime-env-agent-port",
                      "--node-manager-port", "--object-manager-port"], free))
    args = [RAY, "start", "--head", "--block", "--node-ip-address=127.0.0.1", "--num-cpus=2",
            "--dashboard-host=127.0.0.1", f"--temp-dir={temp_dir}", "--include-dashboard=true",
            *[f"{k}={v}" for k, v in ports.items()]]
    log = tmp_path / "ray_start.log"  # a file, not a pipe nobody reads while the head runs
    proc = subprocess.Popen(args, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, cwd=tmp_path)
    address = f"http://127.0.0.1:{dashboard}"
    deadline = time.monotonic() + HEAD_UP_S
    while True:  # the dashboard's job API answers once the head is up
        try:
            r = subprocess.run([RAY, "job", "list", "--address", address], env=env, capture_output=True,
                               text=True, timeout=CLI_S)
            if r.returncode == 0:
                break
            last = f"`ray job list` exited {r.returncode}:\n{tail(r.stdout + r.stderr, 20)}"
        except subprocess.TimeoutExpired:
            last = f"`ray job list` did not answer within {CLI_S}s"
        if proc.poll() is not None:
            pytest.fail(f"ray start exited with {proc.returncode}:\n{tail(log.read_text())}")
        if time.monotonic() > deadline:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(f"the Ray head's job API did not answer within {HEAD_UP_S}s; last: {last}\n"
                        f"ray start's output:\n{tail(log.read_text())}")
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


@pytest.mark.subprocess  # the job runs `decadqn train --mode cluster`
def test_ray_job_submit_runs_a_smoke_run(head, tmp_path):
    runs = tmp_path / "runs"
    # Ray names the node by the machine's address even with --node-ip-address=127.0.0.1:
    # keep the run's services on loopback (anything else needs TLS, test_multihost.py).
    sets = ["train.total_timesteps=5760", "train.test_interval=2880", f"run.run_dir={runs}", "services.host=127.0.0.1"]
    cmd = [RAY, "job", "submit", "--address", head["address"], "--working-dir", ".", "--",
           "decadqn", "train", "--mode", "cluster", "--config", SMALL, *[a for s in sets for a in ("--set", s)],
           "--no-progress"]
    try:
        r = subprocess.run(cmd, cwd=REPO, env=head["env"], capture_output=True, text=True, timeout=RUN_S)
    except subprocess.TimeoutExpired as err:
        said = "".join(x.decode(errors="replace") if isinstance(x, bytes) else (x or "")
                       for x in (err.stdout, err.stderr))
        logs = "\n".join(f"--- {p.name} ---\n{tail(p.read_text(errors='replace'), 15)}"
                         for r in run_dirs(runs) for p in sorted((r / "logs").glob("*.log"))) if runs.exists() else ""
        pytest.fail(f"the smoke run's job did not finish within {RUN_S}s; the job said:\n{tail(said)}\n{logs}")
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
                       timeout=CLI_S)  # the refusal comes at once; generous for a loaded machine
    # Refused by the head: its dashboard answers 403 "Forbidden: Invalid authentication token",
    # which Ray's job SDK raises as this AuthenticationError (a client-side failure, e.g. no
    # token found, reads differently).
    said = r.stdout + r.stderr
    assert r.returncode == 1, said[-2000:]
    assert "AuthenticationError: Authentication failed: Forbidden: Invalid authentication token" in said, said[-2000:]
