"""`decadqn train --mode local` with the W&B (offline) and TensorBoard loggers on: the driver
logs exactly the rows of curves.jsonl to both, and writes the run's provenance once."""
from __future__ import annotations

import json
from pathlib import Path
import subprocess
import sys

import pytest
from svc_helpers import DECADQN, REPO, run_dirs, train_env

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "core"))
from logger_readback import assert_logged, wandb_offline_runs  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def test_local_run_logs_curves_to_wandb_and_tensorboard(tmp_path):
    env = train_env(tmp_path)
    env.update(WANDB_MODE="offline", WANDB_DIR=str(tmp_path / "wandb-home"),
               WANDB_CONFIG_DIR=str(tmp_path / "wandb-home"), WANDB_CACHE_DIR=str(tmp_path / "wandb-home"))
    env.pop("WANDB_API_KEY", None)
    runs = tmp_path / "runs"
    sets = ["train.total_timesteps=10240", "train.test_interval=5120", "train.log_interval=2048",
            "logging.wandb=true", "logging.tensorboard=true", f"run.run_dir={runs}"]
    before = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    done = subprocess.run([DECADQN, "train", "--mode", "local", "--config", "configs/smoke/matrix_climb.yaml",
                           "--no-progress", *[a for s in sets for a in ("--set", s)]],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=540)
    assert done.returncode == 0, done.stdout + done.stderr
    (run,) = run_dirs(runs)
    rows = [json.loads(line) for line in (run / "curves.jsonl").read_text().splitlines() if line.strip()]
    assert {r["kind"] for r in rows} == {"train", "test"} and len(rows) >= 4
    assert any("policy_lag_mean" in r for r in rows), "no train row of the distributed driver"

    # One W&B run, from the driver (no role logs to it), with every row.
    (wb,) = wandb_offline_runs(run)
    assert wb["exited"] and wb["name"] == run.name
    assert_logged(run, rows, [wb["history"]])

    prov = json.loads((run / "provenance.json").read_text())
    after = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    assert prov["git"]["commit"] in (before.strip(), after.strip())
    assert prov["mode"] == "local" and prov["session"] == 1 and "--mode local" in prov["command"]
    assert wb["config"]["provenance"]["git"]["commit"] == prov["git"]["commit"]
