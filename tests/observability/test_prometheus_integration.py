"""A real Prometheus server scrapes a real smoke run through the shipped scrape config,
and every query of every shipped dashboard panel returns data through /api/v1/query."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from obs_helpers import (Prometheus, dashboards, free_port, panel_queries, prometheus_binary,
                         scrape_config_for_test, substitute, variable_queries)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(360)]

# A fused smoke run of the climbing game: ~30 s with compilation on 2 cores. linger_s keeps
# its /metrics up after training so the final values are scraped and queried.
RUN_SCRIPT = """
import sys
from decadqn_core import config as C, presets
from services.fused_run import run_fused
cfg = C.load(presets.resolve("smoke/matrix_climb"), sys.argv[1:])
sys.exit(run_fused(cfg))
"""


def zero_batch(spec, n):
    return {f.name: np.zeros((n, *f.shape), f.np_dtype) for f in spec.fields}


@pytest.fixture(scope="module")
def prometheus_bin():
    binary = prometheus_binary()
    if binary is None:
        pytest.skip("no prometheus binary, and Debian's `prometheus` package could not be installed here")
    return binary


def test_dashboards_have_data_from_a_scraped_smoke_run(tmp_path, prometheus_bin):
    from services import metrics as M
    from services.replay.client import ReplayClient
    from services.replay.spec import sequence_spec

    sd = tmp_path / "sd"
    env = {**os.environ, "DECADQN_PROM_SD_DIR": str(sd), "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false"}
    run = subprocess.Popen(
        [sys.executable, "-c", RUN_SCRIPT, f"run.run_dir={tmp_path / 'runs'}", "run.progress_bar=false",
         "train.total_timesteps=6000", "train.test_interval=1500", "train.log_interval=512",
         "services.metrics.linger_s=600"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines: list[str] = []

    def read():
        for line in run.stdout:
            lines.append(line)

    threading.Thread(target=read, daemon=True).start()

    port = free_port()
    prom = Prometheus(prometheus_bin, scrape_config_for_test(sd, port, tmp_path / "ray_sd.json"), tmp_path / "prom",
                      port)
    replay = None
    stop_traffic = threading.Event()
    try:
        # The run announces itself; its labels are what the replay target gets too.
        deadline = time.monotonic() + 120
        while not list(sd.glob("*.fused.*.json")):
            assert run.poll() is None, "".join(lines)
            assert time.monotonic() < deadline, "the run wrote no discovery file:\n" + "".join(lines)
            time.sleep(0.2)
        labels = M.read_targets(sd)[0]["labels"]
        assert set(labels) == set(M.LABELS) and labels["algorithm"] == "dec_adqn"
        assert labels["environment"] == "matrix_game"

        # A replay server of the same run, with traffic, so the replay panels have data.
        mport = free_port()
        replay = subprocess.Popen(
            [sys.executable, "-m", "services.replay.cli", "--port", "0", "--metrics-port", str(mport),
             "--checkpoint-dir", str(tmp_path / "ckpt"), "--max-size", "64"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        first = replay.stdout.readline()
        assert first.startswith("replay serving on"), first
        target = first.split()[3]
        replay_target = M.register_target(sd, "127.0.0.1", mport, labels, "replay")
        spec = sequence_spec(seq_len=4, num_agents=2, obs_shape=(3,), state_shape=(5,), num_actions=3,
                             hidden=8, critic_hidden=16)
        client = ReplayClient(target)
        client.insert(zero_batch(spec, 8))
        client.checkpoint()

        def traffic():
            while not stop_traffic.wait(0.3):
                client.insert(zero_batch(spec, 4))
                client.sample_batch(4)

        threading.Thread(target=traffic, daemon=True).start()

        # summary.json is written when training ends; the process then lingers for the scrapes.
        run_dir = next(l.split(": ", 1)[1].strip() for l in lines if l.startswith("run directory:"))
        summary_path = Path(run_dir) / "summary.json"
        deadline = time.monotonic() + 240
        while not summary_path.exists():
            assert run.poll() is None, "".join(lines)
            assert time.monotonic() < deadline, "the smoke run did not finish:\n" + "".join(lines)
            time.sleep(0.5)
        summary = json.loads(summary_path.read_text())

        # Both targets are scraped through file-based discovery.
        deadline = time.monotonic() + 30
        while True:
            ups = {t["labels"]["instance"]: t["health"] for t in prom.targets() if t["labels"]["job"] == "decadqn"}
            if len(ups) == 2 and set(ups.values()) == {"up"}:
                break
            assert time.monotonic() < deadline, ups
            time.sleep(0.5)

        # The scraped numbers are the run's: its env steps and its last test.
        sel = f'{{run="{labels["run"]}"}}'
        deadline = time.monotonic() + 30
        while True:
            got = prom.query(f"decadqn_env_steps_total{sel}")
            if got and float(got[0]["value"][1]) == summary["env_steps"]:
                break
            assert time.monotonic() < deadline, (got, summary)
            time.sleep(0.5)
        last_test = prom.query(f"decadqn_test_return{sel}")
        assert float(last_test[0]["value"][1]) == pytest.approx(summary["final_test_return"])

        # Every panel query and every variable of every shipped dashboard has data.
        boards = dashboards()
        assert set(boards) == {"decadqn-training.json", "decadqn-replay.json"}
        empty = {}
        deadline = time.monotonic() + 30
        while True:
            empty = {}
            for name, board in boards.items():
                for title, expr in panel_queries(board):
                    result = prom.query(substitute(expr))
                    if not result:
                        empty[(name, title, expr)] = "empty"
                    elif not any(math.isfinite(float(r["value"][1])) for r in result):
                        empty[(name, title, expr)] = "only NaN/Inf"
                for var, definition in variable_queries(board):
                    inner = definition[len("label_values("):-1]
                    series, label = inner.rsplit(",", 1)
                    values = prom.api(f"label/{label.strip()}/values", **{"match[]": substitute(series)})
                    if not values:
                        empty[(name, "variable " + var, definition)] = "empty"
            if not empty or time.monotonic() > deadline:
                break
            time.sleep(1)
        assert not empty, "queries without data:\n" + "\n".join(f"{k}: {v}" for k, v in empty.items())
        n_queries = sum(len(panel_queries(b)) for b in boards.values())
        assert n_queries >= 30
        replay_target.remove()
    finally:
        stop_traffic.set()
        if replay is not None:
            replay.terminate()
            replay.wait(30)
        run.terminate()  # it lingers for the scrapes
        run.wait(30)
        prom.stop()
