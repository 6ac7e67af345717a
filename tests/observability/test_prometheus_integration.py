"""A real Prometheus server scrapes a real distributed smoke run (`decadqn train --mode
local`: Ray, gRPC on 127.0.0.1) through the shipped scrape config: every role's exporter is
found through file-based discovery, every query of every shipped dashboard panel returns data
through /api/v1/query while the run trains, and after Ctrl-C the scraped final numbers are the
run's summary."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading

from obs_helpers import (
    Prometheus,
    dashboards,
    free_port,
    panel_queries,
    scrape_config_for_test,
    substitute,
    variable_queries,
)
import pytest
from run_waits import log_tail, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

DECADQN = str(Path(sys.executable).with_name("decadqn"))
ROOT = Path(__file__).resolve().parents[2]
NUM_ACTORS = 2
# Every process of the run: the test waits for all of them, since a role it did not name could
# announce its exporter after the others and be missing from what the test expects.
ROLES = {"driver", "learner", "evaluator", "replay"} | {f"actor{i}" for i in range(NUM_ACTORS)}
# Still in flight when the queries run however slow the machine: held at HOLD env steps of a
# far larger budget, with tests and metrics going on, until the test's Ctrl-C.
HOLD = 65536
# The rate window the panels' queries are evaluated with: the whole run so far. A held run's
# counters stand still, so over a short window a latency quantile is NaN (no requests) and
# a rate is 0; over the run it is what the run did, whichever moment the query comes.
WINDOW = "1h"
OVERRIDES = ["train.total_timesteps=2000000", "train.test_interval=4096", "train.log_interval=1024",
             "services.metrics.linger_s=600", "run.progress_bar=false",
             f"services.num_actors={NUM_ACTORS}"]


@pytest.fixture
def prometheus_bin(prometheus_server):
    if prometheus_server is None:
        pytest.skip("NOT RUN: no prometheus server (listed in the session's NOT RUN report)")
    return prometheus_server


def empty_queries(prom) -> dict:
    empty = {}
    for name, board in dashboards().items():
        for title, expr in panel_queries(board):
            result = prom.query(substitute(expr, WINDOW))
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
    return empty


def test_dashboards_have_data_from_a_scraped_distributed_run(tmp_path, prometheus_bin):
    from services.observe import metrics as M

    sd = tmp_path / "sd"
    env = {k: v for k, v in os.environ.items() if k not in ("DECADQN_TOKEN", "RAY_ADDRESS")}
    env.update(DECADQN_PROM_SD_DIR=str(sd), PYTHONUNBUFFERED="1")
    sets = [a for o in OVERRIDES + [f"run.run_dir={tmp_path / 'runs'}"] for a in ("--set", o)]
    runs = tmp_path / "runs"
    run = subprocess.Popen([DECADQN, "train", "--mode", "local", "--config", "configs/smoke/matrix_climb.yaml", *sets,
                            "--hold-at-env-steps", str(HOLD)],
                           cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           start_new_session=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(run.stdout), daemon=True).start()
    alive = lambda: run.poll() is None
    tail = lambda: log_tail(next((p.parent for p in runs.glob("*/config.yaml")), None), lines)

    port = free_port()
    prom = Prometheus(prometheus_bin, scrape_config_for_test(sd, port, tmp_path / "ray_sd.json"), tmp_path / "prom",
                      port)
    try:
        # Every role announces its own exporter, all with the run's four labels.
        def roles():
            names = {p.name.split(".")[1] for p in sd.glob("*.json")}
            return names if ROLES <= names else None
        wait_for(roles, 600, "a discovery file of every role", alive=alive, tail=tail)
        groups = M.read_targets(sd)
        labels = groups[0]["labels"]
        assert all(g["labels"] == labels for g in groups) and set(labels) == set(M.LABELS)
        assert labels["algorithm"] == "dec_adqn" and labels["environment"] == "matrix_game"
        n_targets = len({t for g in groups for t in g["targets"]})
        assert n_targets == len(groups) >= len(ROLES)  # one exporter, one port, per process

        seen = {}

        def all_up():
            # The discovery files are read again each time: what Prometheus must find is what
            # the run announces now.
            wanted = {t for g in M.read_targets(sd) for t in g["targets"]}
            seen.clear()
            seen.update({t["labels"]["instance"]: (t["health"], t.get("lastError", ""))
                         for t in prom.targets() if t["labels"]["job"] == "decadqn"})
            return set(seen) == wanted and all(h == "up" for h, _ in seen.values())
        wait_for(all_up, 300, "every role's target up in Prometheus", alive=alive,
                 tail=lambda: f"announced: {sorted(t for g in M.read_targets(sd) for t in g['targets'])}\n"
                              f"Prometheus: {seen}\n{tail()}")

        # While it trains: every panel query and every variable of every shipped dashboard has data.
        boards = dashboards()
        assert set(boards) == {"decadqn-training.json", "decadqn-replay.json"}
        assert sum(len(panel_queries(b)) for b in boards.values()) >= 30
        last = {}

        def no_empty():
            last.clear()
            last.update(empty_queries(prom))
            return not last
        try:
            wait_for(no_empty, 600, "data for every dashboard query", alive=alive, tail=tail)
        except AssertionError:
            raise AssertionError("queries without data:\n"
                                 + "\n".join(f"{k}: {v}" for k, v in last.items())) from None

        # Each counter has one owner: the learner's updates are not also counted by the driver.
        sel = f'{{run="{labels["run"]}"}}'
        owners = {r["metric"]["instance"] for r in prom.query(f"decadqn_learner_updates_total{sel}")}
        assert len(owners) == 1

        # Ctrl-C: every role stops and checkpoints; the lingering exporters keep the final values.
        os.killpg(run.pid, signal.SIGINT)
        (run_dir,) = [p.parent for p in (tmp_path / "runs").glob("*/config.yaml")]
        # summary.json is written when every role has stopped; the driver then lingers.
        wait_for(lambda: (run_dir / "summary.json").exists(), 600, "the summary after Ctrl-C", alive=alive, tail=tail)
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["interrupted"] and summary["grad_steps"] > 0

        def final(expr, expected, tol=0.0):
            got = prom.query(expr)
            return got and abs(float(got[0]["value"][1]) - expected) <= tol
        wait_for(lambda: final(f"sum(decadqn_learner_updates_total{sel})", summary["grad_steps"]), 120,
             "the learner's final update count", tail=tail)
        from decadqn_core import config as C

        t = C.load(run_dir / "config.yaml").train
        # Env steps: the actors' counters; a rollout claimed as the stop arrived may be counted
        # by the run's summary and not by its actor.
        wait_for(lambda: final(f"sum(decadqn_env_steps_total{sel})", summary["env_steps"], t.num_envs * t.num_steps),
             120, "the actors' final env steps", tail=tail)
        wait_for(lambda: final(f"max(decadqn_test_return{sel})", summary["final_test_return"], 1e-6), 120,
             "the final greedy test return", tail=tail)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGTERM)
            try:
                run.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(run.pid, signal.SIGKILL)
        prom.stop()
