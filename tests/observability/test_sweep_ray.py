"""The CI sweep through a real `ray start --head` and `ray job submit`, then `decadqn report`
on it; a rerun skips the finished runs; a run that fails does not stop the others; a real
Prometheus finds the runs and Ray's own metrics through the shipped scrape config."""
from __future__ import annotations

import json
import subprocess
import sys
import time

from obs_helpers import ROOT, Prometheus, free_port, scrape_config_for_test
import pytest
import yaml

# A safety net, not a speed check (the head's start counts in the first test's time).
pytestmark = [pytest.mark.slow, pytest.mark.ray, pytest.mark.subprocess, pytest.mark.timeout(3600)]

# Limits for what will happen: generous, each wait returns as soon as it has happened, and a
# loaded machine may take many times longer than an idle one.
JOB_S, REPORT_S, SCRAPE_S = 1500, 600, 300


def submit(head, *entrypoint: str):
    """`ray job submit` of one sweep; a job that does not finish in JOB_S fails the test with
    what it said so far."""
    try:
        return head.submit(*entrypoint, timeout=JOB_S)
    except subprocess.TimeoutExpired as err:
        said = "".join(x.decode(errors="replace") if isinstance(x, bytes) else (x or "")
                       for x in (err.stdout, err.stderr))
        pytest.fail(f"`ray job submit {' '.join(entrypoint)}` did not finish within {JOB_S}s; it said:\n"
                    f"{said[-6000:]}")


@pytest.fixture(scope="module")
def ray_head(shared_ray_head):
    return shared_ray_head  # the session's (tests/ray_head.py): the sweeps are jobs on it


def summary_of(sweep_dir):
    return json.loads((sweep_dir / "sweep_summary.json").read_text())


@pytest.mark.prometheus  # its Ray-metrics part
def test_ci_sweep_through_ray_job_submit_then_report_and_rerun(tmp_path, ray_head, prometheus_server):
    out = tmp_path / "ci-sweep"
    prom = None
    binary = prometheus_server  # None (never under CI: the fixture fails): its Ray-metrics part is NOT RUN
    if binary is not None:
        port = free_port()
        prom = Prometheus(binary, scrape_config_for_test(ray_head.sd_dir, port, ray_head.sd_file),
                          tmp_path / "prom", port)
    try:
        r = submit(ray_head, "python", "-m", "services.cli", "sweep", "configs/sweeps/ci.yaml", "--out", str(out))
        assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
        assert "succeeded" in r.stdout + r.stderr
        s = summary_of(out)
        assert s["complete"] and s["counts"]["finished"] == 4 and s["counts"]["skipped"] == 0
        keys = sorted(e["key"] for e in s["runs"])
        assert keys == ["climb/dec_adqn/seed0", "climb/dec_adqn/seed1", "climb/vdn/seed0", "climb/vdn/seed1"]
        for e in s["runs"]:
            run = out / e["key"]
            summary = json.loads((run / "summary.json").read_text())
            cfg = yaml.safe_load((run / "config.yaml").read_text())
            # Whole rollouts up to total_timesteps, never past it (fused runs overshot to whole log chunks).
            t = cfg["train"]
            steps = t["total_timesteps"] // (t["num_envs"] * t["num_steps"]) * t["num_envs"] * t["num_steps"]
            assert e["state"] == "finished" and e["env_steps"] == summary["env_steps"] == steps <= 3000
            assert e["final_test_return"] == summary["final_test_return"]
            assert cfg["algo"]["name"] == e["algorithm"] and cfg["train"]["seed"] == e["seed"]

        if prom is not None:
            # Ray's own metrics, found through the discovery file Ray's head writes.
            deadline = time.monotonic() + SCRAPE_S
            while not prom.query('up{job="ray"} == 1'):
                assert time.monotonic() < deadline, \
                    f"Prometheus found no up Ray target within {SCRAPE_S}s; its targets: {prom.targets()}"
                time.sleep(1)
            assert prom.query('count({job="ray", __name__=~"ray_.+"})')
            # The runs were scraped while they ran (their targets are gone now: look back).
            got = prom.query('max by (run) (max_over_time(decadqn_env_steps_total{run=~"ci/.*"}[10m]))')
            assert {g["metric"]["run"] for g in got} <= {f"ci/{k}" for k in keys} and got, got

        # The report holds the runs' numbers.
        rep = subprocess.run([sys.executable, "-m", "services.cli", "report", str(out), "--reps", "200"],
                             capture_output=True,
                             text=True, timeout=REPORT_S, cwd=ROOT)
        assert rep.returncode == 0, rep.stdout[-4000:] + rep.stderr[-4000:]
        assert (out / "report" / "climb.png").stat().st_size > 5000  # named by the sweep's task
        for name in ("curves.png", "iqm.png", "performance_profile.png", "probability_of_improvement.png"):
            assert (out / "report" / name).exists(), name
        res = json.loads((out / "report" / "results.json").read_text())["results"]["climb"]
        for algo in ("dec_adqn", "vdn"):
            finals = {str(e["seed"]): e["final_test_return"] for e in s["runs"] if e["algorithm"] == algo}
            assert res[algo]["seeds"] == finals and res[algo]["n"] == 2
        md = (out / "report" / "results.md").read_text()
        assert "| climb | matrix_game | test return |" in md and "Dec-ADQN" in md and "VDN" in md
        assert "### Across 1 tasks (climb)" in md and "| Dec-ADQN | VDN |" in md
        for e in s["runs"]:
            assert f"| {e['seed']} | finished | {e['env_steps']} |" in md

        # A rerun skips every finished run and leaves their files alone. (Whether it is also
        # quicker than the first is the machine's business: what it did is checked instead.)
        before = {e["key"]: (out / e["key"] / "summary.json").stat().st_mtime_ns for e in s["runs"]}
        r2 = submit(ray_head, "python", "-m", "services.cli", "sweep", "configs/sweeps/ci.yaml", "--out", str(out))
        assert r2.returncode == 0, r2.stdout[-4000:] + r2.stderr[-4000:]
        assert "4 already finished (skipped), 0 to run" in r2.stdout
        s2 = summary_of(out)
        assert s2["counts"]["skipped"] == 4 and all(e["skipped"] for e in s2["runs"])
        assert before == {e["key"]: (out / e["key"] / "summary.json").stat().st_mtime_ns for e in s2["runs"]}
    finally:
        if prom is not None:
            prom.stop()


def test_a_failed_run_does_not_stop_the_sweep(tmp_path, ray_head):
    # A metrics bind address that is not this machine's (TEST-NET-1): a real operator mistake,
    # and the run fails at start. (A taken fixed port no longer fails: it falls back to a free one.)
    sweep = tmp_path / "mixed.yaml"
    sweep.write_text(yaml.safe_dump({
        "name": "mixed", "algorithms": ["vdn"], "seeds": [0], "concurrency": 1,
        "resources": {"num_cpus": 1},
        "environments": {
            "busy": {"config": "smoke/matrix_climb", "overrides": {"services.metrics.host": "192.0.2.1"}},
            "climb": {"config": "smoke/matrix_climb"},
        },
        "overrides": {"train.total_timesteps": 1500, "train.test_interval": 1000, "train.log_interval": 512},
    }))
    out = tmp_path / "mixed"
    r = submit(ray_head, "python", "-m", "services.cli", "sweep", str(sweep), "--out", str(out))
    assert r.returncode != 0, "the job fails when a run failed"
    s = summary_of(out)
    states = {e["key"]: e for e in s["runs"]}
    assert states["busy/vdn/seed0"]["state"] == "failed"
    assert "Cannot assign requested address" in states["busy/vdn/seed0"]["error"]
    assert "Cannot assign requested address" in (out / "busy" / "vdn" / "seed0" / "error.txt").read_text()
    # The run after the failed one still ran to the end.
    assert states["climb/vdn/seed0"]["state"] == "finished"
    assert (out / "climb" / "vdn" / "seed0" / "summary.json").exists()
    assert s["complete"] and s["counts"] == {"failed": 1, "finished": 1, "skipped": 0}
    assert "1 of 2 runs did not finish" in r.stdout + r.stderr


def test_a_cluster_mode_sweep_run_joins_the_jobs_cluster(tmp_path, ray_head):
    # The run's roles (replay, learner, actors, evaluator) get their own placement on the
    # sweep's cluster; the run's task itself reserves no CPU so that they fit on 2 CPUs.
    sweep = tmp_path / "cluster.yaml"
    sweep.write_text(yaml.safe_dump({
        "name": "clu", "algorithms": ["vdn"], "seeds": [0], "mode": "cluster", "resources": {"num_cpus": 0},
        "environments": {"climb": {"config": "smoke/matrix_climb"}},
        "overrides": {"train.total_timesteps": 1500, "train.test_interval": 1000, "train.log_interval": 512,
                      # Ray names this node by the machine's address even when started on
                      # 127.0.0.1: keep the run's services on loopback (else they need TLS).
                      "services.host": "127.0.0.1"},
    }))
    out = tmp_path / "clu"
    r = submit(ray_head, "python", "-m", "services.cli", "sweep", str(sweep), "--out", str(out))
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    run = out / "climb" / "vdn" / "seed0"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["mode"] == "cluster" and summary["completed"] and summary["env_steps"] >= 1024
    (entry,) = summary_of(out)["runs"]
    assert entry["state"] == "finished" and entry["env_steps"] == summary["env_steps"]


def test_ray_job_stop_of_a_sweep_saves_its_running_run_and_the_rerun_carries_it_on(tmp_path, ray_head):
    # `ray job stop` sends the sweep's driver SIGTERM. The run in flight is frozen (SIGSTOP of
    # its worker) from before the stop until the driver has asked it to stop: the stop cannot
    # come after the run's end, however fast or slow this machine is.
    import psutil
    from ray.job_submission import JobSubmissionClient
    from run_waits import wait_for

    total = 204800
    sweep = tmp_path / "stopped.yaml"
    sweep.write_text(yaml.safe_dump({
        "name": "stopped", "algorithms": ["dec_adqn"], "seeds": [0, 1], "concurrency": 1,
        "resources": {"num_cpus": 1}, "environments": {"climb": {"config": "smoke/matrix_climb"}},
        "overrides": {"train.total_timesteps": total, "train.log_interval": 4096, "train.test_interval": 0},
    }))
    out = tmp_path / "stopped"
    first = out / "climb" / "dec_adqn" / "seed0"
    job_id = f"decadqn-sweep-stop-{time.time_ns() % 10**9}"
    r = ray_head.submit("python", "-m", "services.cli", "sweep", str(sweep), "--out", str(out),
                        options=("--no-wait", "--submission-id", job_id))
    assert r.returncode == 0, r.stdout + r.stderr
    client = JobSubmissionClient(ray_head.dashboard)
    logs = lambda: client.get_job_logs(job_id)
    status = lambda: str(client.get_job_status(job_id).value)
    try:
        wait_for(lambda: (first / "curves.jsonl").exists() and (first / "curves.jsonl").read_text().count("\n") >= 1,
                 600, "the first run's first curve row", alive=lambda: status() in ("PENDING", "RUNNING"),
                 tail=lambda: logs()[-4000:])
        worker = psutil.Process(json.loads((first / "provenance.json").read_text())["pid"])
        worker.suspend()
        try:
            stopping = subprocess.Popen([str(ROOT / ".venv" / "bin" / "ray"), "job", "stop", "--address",
                                         ray_head.dashboard, job_id], env=ray_head.env, cwd=ROOT,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            wait_for(lambda: "asking the 1 run(s) in flight to stop" in logs(), 120,
                     "the driver asking its run in flight to stop", tail=lambda: logs()[-4000:])
        finally:
            worker.resume()
        said, _ = stopping.communicate(timeout=600)
        assert stopping.returncode == 0, said
    finally:
        if status() in ("PENDING", "RUNNING"):
            client.stop_job(job_id)
    text = logs()
    assert status() == "STOPPED", text[-4000:]
    assert "stopped by SIGTERM: 1 run(s) interrupted, 1 not started, 0 finished" in text, text[-4000:]
    assert "Traceback" not in text, text[-4000:]
    runs = {e["key"]: e for e in summary_of(out)["runs"]}
    assert runs["climb/dec_adqn/seed0"]["state"] == "interrupted" and runs["climb/dec_adqn/seed1"]["state"] == "pending"
    assert not summary_of(out)["complete"]
    saved = json.loads((first / "summary.json").read_text())
    assert saved["interrupted"] and 0 < saved["env_steps"] < total, saved
    assert list((first / "checkpoints" / "fused").glob("*"))  # its resume state
    assert not worker.is_running() or "decadqn-run" not in " ".join(worker.cmdline())  # nothing left training

    # The same command again: the interrupted run carries on from its saved state (its curve
    # continues, no row twice), the one never started runs whole.
    r = submit(ray_head, "python", "-m", "services.cli", "sweep", str(sweep), "--out", str(out))
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    s = summary_of(out)
    assert s["complete"] and s["counts"]["finished"] == 2, s
    rows = [json.loads(line) for line in (first / "curves.jsonl").read_text().splitlines()]
    train_steps = [row["env_steps"] for row in rows if row.get("kind") == "train"]
    assert train_steps == sorted(set(train_steps)) and train_steps[-1] == total, train_steps
    assert saved["env_steps"] in train_steps
    assert json.loads((first / "summary.json").read_text())["completed"]
    assert "resuming from" in r.stdout + r.stderr
