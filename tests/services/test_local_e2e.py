"""`decadqn train --mode local` for real: Ray on this machine, gRPC on 127.0.0.1, jaxmarl
SMAX 3m on its smoke preset, with every observer a user would attach: the W&B (offline) and
TensorBoard loggers, and a real Prometheus server scraping the run through the shipped
scrape config and dashboards.

One run serves every check here (a local run costs minutes on 2 cores): the module fixture
drives it through its life once and keeps what it saw; each test asserts one promise.

1. Prometheus scrapes the run from its start, and the run is held at HOLD env steps (still
   in flight however fast the machine), so the checks always meet a training run: every
   role's exporter is found through file-based discovery and every shipped dashboard query
   has data.
2. It is interrupted like Ctrl-C in a terminal (SIGINT to its whole process group), which
   must checkpoint and stop every role and write the summary; the lingering exporters keep
   the final numbers for Prometheus, and a second Ctrl-C ends the linger.
3. `--resume` finishes it with continuous counters and the fused trainer's exact number of
   updates; the final parameters, tested on many episodes from one key, beat a random policy
   on the same episodes.
4. Both sessions' curve rows are in W&B and TensorBoard, with the run's provenance."""
from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
import re
import shutil
import signal
import subprocess
import sys
import threading

import jax
import pytest
from run_waits import log_tail, wait_for
from svc_helpers import DECADQN, REPO, read_rows, run_dirs, train_env

from decadqn_core import config as C
from decadqn_core.envs import make_env
from decadqn_core.fused import eval_key
from decadqn_core.rollout import make_evaluate
from decadqn_core.update import build
from services import run_config as RC

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "core"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "observability"))
from logger_readback import assert_logged, wandb_offline_runs  # noqa: E402
from obs_helpers import (  # noqa: E402
    Prometheus,
    dashboards,
    free_port,
    panel_queries,
    scrape_config_for_test,
    substitute,
    variable_queries,
)

pytestmark = [pytest.mark.slow, pytest.mark.ray, pytest.mark.subprocess, pytest.mark.timeout(3600)]

PRESET = "configs/smoke/smax_3m.yaml"
NUM_ACTORS = 2
# Every process of the run: the scrape waits for all of them, since a role it did not name
# could announce its exporter after the others and be missing from what it expects.
ROLES = {"driver", "learner", "evaluator", "replay"} | {f"actor{i}" for i in range(NUM_ACTORS)}
HOLD = 20480  # the first session stops taking env steps here; the resumed one finishes
# The rate window of the panels' queries: the whole run so far. A held run's counters stand
# still, so over a short window a latency quantile is NaN (no requests) and a rate is 0.
WINDOW = "1h"
LINGER_S = 600  # the exporters outlive the stop until the test's second Ctrl-C ends it
# The learning check: the final parameters' greedy test on this many episodes, and the
# random policy on the same episodes (one key). The run's own tests (16 episodes, one
# non-reproducible run) are too few to judge learning by.
JUDGE_EPISODES = 256


def overrides(runs: Path, linger: bool) -> list[str]:
    return ["train.total_timesteps=40960", "train.test_interval=8192",
            "services.learner_checkpoint_interval_s=20", f"services.num_actors={NUM_ACTORS}",
            "logging.wandb=true", "logging.tensorboard=true",
            f"services.metrics.linger_s={LINGER_S if linger else 0}", f"run.run_dir={runs}"]


@dataclasses.dataclass
class Seen:
    """What the fixture saw of the run, for the tests to judge."""

    run: Path
    first_rc: int
    first_out: str
    first: dict                      # summary.json after Ctrl-C
    resumed: subprocess.CompletedProcess
    final: dict                      # summary.json after --resume
    rev_before: str
    prom: dict | None = None         # what Prometheus answered (None: no server)
    prom_error: str | None = None    # the first wait or check of the scrape that failed


def _empty_queries(prom) -> dict:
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
            if not prom.api(f"label/{label.strip()}/values", **{"match[]": substitute(series)}):
                empty[(name, "variable " + var, definition)] = "empty"
    return empty


def _scrape_while_held(prom, sd: Path, seen: dict, alive, tail) -> None:
    from services.observe import metrics as M

    def roles():
        names = {p.name.split(".")[1] for p in sd.glob("*.json")}
        return names if ROLES <= names else None
    wait_for(roles, 600, "a discovery file of every role", alive=alive, tail=tail)
    groups = M.read_targets(sd)
    seen["groups"] = groups
    targets: dict = {}

    def all_up():
        # The discovery files are read again each time: what Prometheus must find is what
        # the run announces now.
        wanted = {t for g in M.read_targets(sd) for t in g["targets"]}
        targets.clear()
        targets.update({t["labels"]["instance"]: (t["health"], t.get("lastError", ""))
                        for t in prom.targets() if t["labels"]["job"] == "decadqn"})
        return set(targets) == wanted and all(h == "up" for h, _ in targets.values())
    wait_for(all_up, 300, "every role's target up in Prometheus", alive=alive,
             tail=lambda: f"announced: {sorted(t for g in M.read_targets(sd) for t in g['targets'])}\n"
                          f"Prometheus: {targets}\n{tail()}")
    empty: dict = {}

    def no_empty():
        empty.clear()
        empty.update(_empty_queries(prom))
        return not empty
    try:
        wait_for(no_empty, 600, "data for every dashboard query", alive=alive, tail=tail)
    finally:
        seen["empty"] = dict(empty)
    sel = f'{{run="{groups[0]["labels"]["run"]}"}}'
    seen["selector"] = sel
    seen["update_owners"] = {r["metric"]["instance"] for r in prom.query(f"decadqn_learner_updates_total{sel}")}


def _final_scrape(prom, seen: dict, summary: dict, run: Path, tail) -> None:
    sel = seen["selector"]
    t = C.load(run / "config.yaml").train
    got: dict = {}

    def final(name, expr, expected, tol=0.0):
        answer = prom.query(expr)
        got[name] = float(answer[0]["value"][1]) if answer else None
        return got[name] is not None and abs(got[name] - expected) <= tol
    wait_for(lambda: final("updates", f"sum(decadqn_learner_updates_total{sel})", summary["grad_steps"]), 120,
             "the learner's final update count", tail=lambda: f"{got}\n{tail()}")
    # Env steps: the actors' counters; a rollout claimed as the stop arrived may be counted
    # by the run's summary and not by its actor.
    wait_for(lambda: final("env_steps", f"sum(decadqn_env_steps_total{sel})", summary["env_steps"],
                           t.num_envs * t.num_steps), 120, "the actors' final env steps",
             tail=lambda: f"{got}\n{tail()}")
    wait_for(lambda: final("test_return", f"max(decadqn_test_return{sel})", summary["final_test_return"], 1e-6),
             120, "the final greedy test return", tail=lambda: f"{got}\n{tail()}")
    seen["final"] = dict(got)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> Seen:
    tmp = tmp_path_factory.mktemp("local-run")
    prometheus_bin = shutil.which("prometheus")
    env = train_env(tmp)
    # A learning run (40,960 env steps): compiled at full optimisation, as `learning` tests are
    # (tests/conftest.py, full_optimisation); a module fixture comes before that fixture.
    env["JAX_DISABLE_MOST_OPTIMIZATIONS"] = "0"
    sd = tmp / "sd"
    wandb_home = str(tmp / "wandb-home")
    env.update(DECADQN_PROM_SD_DIR=str(sd), WANDB_MODE="offline", WANDB_DIR=wandb_home,
               WANDB_CONFIG_DIR=wandb_home, WANDB_CACHE_DIR=wandb_home)
    env.pop("WANDB_API_KEY", None)
    runs = tmp / "runs"
    sets = [a for o in overrides(runs, prometheus_bin is not None) for a in ("--set", o)]
    rev_before = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                                text=True).stdout.strip()
    proc = subprocess.Popen([DECADQN, "train", "--mode", "local", "--config", PRESET, *sets,
                             "--hold-at-env-steps", str(HOLD)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    output: list[str] = []
    reader = threading.Thread(target=lambda: output.extend(proc.stdout), daemon=True)
    reader.start()
    run = None
    alive = lambda: proc.poll() is None
    tail = lambda: log_tail(run, output)
    prom, prom_seen, prom_error = None, None, None
    try:
        run = wait_for(lambda: run_dirs(runs)[0] if runs.exists() and run_dirs(runs) else None, 300,
                       "the run directory", alive=alive, tail=tail)
        if prometheus_bin is not None:
            # Scraping from the start, as a dashboard would: a rate needs two samples with an
            # increase between them, and once the run is held its inserts stand still (started
            # at the hold, a loaded machine's Prometheus first scraped replay after its last
            # insert, and the insert-latency panel had no data).
            port = free_port()
            prom = Prometheus(prometheus_bin, scrape_config_for_test(sd, port, tmp / "ray_sd.json"), tmp / "prom",
                              port)
        wait_for(lambda: any(r["env_steps"] >= 16384 for r in read_rows(run, "test")), 1200,
                 "a test row past 16384 env steps", alive=alive, tail=tail)
        wait_for(lambda: any("held at " in line for line in output), 600,
                 f"the run held at {HOLD} env steps", alive=alive, tail=tail)
        if prom is not None:
            prom_seen = {}
            try:
                _scrape_while_held(prom, sd, prom_seen, alive, tail)
            except AssertionError as err:
                prom_error = f"while held: {err}"
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
        wait_for(lambda: (run / "summary.json").exists(), 900, "the summary after Ctrl-C", alive=alive, tail=tail)
        first = json.loads((run / "summary.json").read_text())
        if prom is not None:
            if prom_error is None:
                try:
                    _final_scrape(prom, prom_seen, first, run, tail)
                except AssertionError as err:
                    prom_error = f"after Ctrl-C: {err}"
            # The driver lingers for the last scrape; a signal ends that once it says so (a
            # signal before would force the exit of a stop in progress).
            wait_for(lambda: not alive() or "metrics linger" in (run / "logs" / "driver.log").read_text(), 120,
                     "the driver's linger", tail=tail)
            if alive():
                os.killpg(proc.pid, signal.SIGINT)
        wait_for(lambda: proc.poll() is not None, 300, "the run to exit after Ctrl-C", tail=tail)
        reader.join(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        if prom is not None:
            prom.stop()
    # No linger this time: nothing scrapes the resumed session, whose config would otherwise
    # keep its exporters (and the test) waiting out the first session's 600 s.
    resumed = subprocess.run([DECADQN, "train", "--resume", str(run), "--no-progress",
                              "--set", "services.metrics.linger_s=0"], cwd=REPO, env=env,
                             capture_output=True, text=True, timeout=1800)  # only a hang reaches it
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    final = json.loads((run / "summary.json").read_text())
    return Seen(run=run, first_rc=proc.returncode, first_out="".join(output), first=first, resumed=resumed,
                final=final, rev_before=rev_before, prom=prom_seen, prom_error=prom_error)


def test_ctrl_c_checkpoints_and_stops_every_role(local_run):
    run, out, first = local_run.run, local_run.first_out, local_run.first
    assert local_run.first_rc == 130, out[-4000:]
    assert "resume with: decadqn train --resume" in out, out[-4000:]
    # Its output is a pipe, not a terminal: no progress bar (each refresh was a line of its own
    # in `ray job logs` and files); the driver's log and the curves say the same.
    assert "upd=" not in out and "sps=" not in out, out[-2000:]
    assert first["interrupted"] and not first["completed"]
    cfg = C.load(run / "config.yaml")
    assert 0 < first["grad_steps"] < RC.target_grad_steps(cfg)
    assert first["env_steps"] <= HOLD + cfg.train.num_envs * cfg.train.num_steps * NUM_ACTORS
    # Ctrl-C checkpointed the learner at its last update and the replay with its contents.
    assert first["learner_checkpoint"].endswith(f"ckpt-{first['grad_steps']:010d}.msgpack")
    assert list((run / "checkpoints" / "replay" / "replay").glob("ckpt-*.npz"))
    for role in ROLES:
        assert (run / "logs" / f"{role}.log").exists(), role


def test_resume_finishes_with_the_exact_updates_and_continuous_curves(local_run):
    run, first, final = local_run.run, local_run.first, local_run.final
    cfg = C.load(run / "config.yaml")
    assert final["completed"] and not final["interrupted"]
    assert final["env_steps"] == cfg.train.total_timesteps
    # Batches the learner had drawn but not applied when it stopped are given back to replay's
    # rate limiter when the restored learner starts, so the resumed run makes exactly the
    # fused trainer's number of updates.
    target = RC.target_grad_steps(cfg)
    assert final["grad_steps"] == target, (final["grad_steps"], target)
    learner_log = (run / "logs" / "learner.log").read_text()
    restored = re.findall(r"restored (\S+) at (\d+) gradient steps", learner_log)
    assert restored and int(restored[-1][1]) == first["grad_steps"]
    # The limiter is aligned to the restored count: with no alignment (or a wrong one) the
    # count above would be off; where it moved, it moved to the restored updates.
    for updates, _change in re.findall(r"rate limiter aligned to (\d+) updates \(([+-]\d+) sequences\)",
                                       learner_log):
        assert int(updates) == first["grad_steps"]
    train = read_rows(run, "train")
    grads = [r["grad_steps"] for r in train]
    assert grads == sorted(grads), "gradient steps go backwards in the curve"
    # The curve ends at the learner's final count: its last updates make a row even when no
    # rollout came after them (the driver dropped those); the rows with episodes carry returns.
    assert train[-1]["grad_steps"] == final["grad_steps"] and "loss" in train[-1], train[-1]
    # A row has the learner's metrics when it made updates since the row before. Which row is
    # the last with episodes is the run's timing: a resumed run's actors can take their last
    # claims before the restored learner's first update (seen: the 29696 and 37888 rows of a
    # resume from 40 updates), so every such row is checked, not the last.
    # Pairs within one session: the resumed session's first row starts at the restored count,
    # more than the first session's last row without an update of its own (ci25: 23552 at 18).
    same_session = lambda a, b: (a["env_steps"] <= first["env_steps"]) == (b["env_steps"] <= first["env_steps"])
    both = [r for prev, r in zip(train, train[1:])
            if r["grad_steps"] > prev["grad_steps"] and "train_return" in r and same_session(prev, r)]
    assert both, [(r["env_steps"], r["grad_steps"], sorted(r)) for r in train]
    for r in both:
        assert all(k in r for k in ("loss", "train_return", "policy_lag_mean", "learner_wait_frac")), r
        assert math.isfinite(r["loss"]) and math.isfinite(r["train_return"]), r
    tests = read_rows(run, "test")
    assert [t["env_steps"] for t in tests] == sorted(t["env_steps"] for t in tests)
    assert tests[0]["env_steps"] == 0 and tests[-1]["env_steps"] == cfg.train.total_timesteps


@pytest.mark.learning
def test_the_final_policy_beats_a_random_one_on_the_same_episodes(local_run):
    """The greedy test of the final parameters against the uniformly random policy, both on
    JUDGE_EPISODES episodes from one key: reproducible from the checkpoint, and enough
    episodes that the gap is not noise."""
    from services.roles.learner import LearnerCore

    run = local_run.run
    cfg = C.load(run / "config.yaml")
    core = LearnerCore(cfg)
    assert core.restore(Path(local_run.final["learner_checkpoint"]).parent) is not None
    assert core.grad_steps == local_run.final["grad_steps"]
    env = make_env(cfg.env)
    agent = build(cfg, env.spec).model.agent
    key = eval_key(cfg, cfg.train.total_timesteps)
    params = core.agent_params()
    # One program for both policies (ε is an argument): a second compile of this scan at full
    # optimisation would cost as much as running it.
    judge = jax.jit(lambda p, k, eps: make_evaluate(env, agent, JUDGE_EPISODES, eps=eps)(p, k))
    greedy = jax.device_get(judge(params, key, 0.0))
    rand = jax.device_get(judge(params, key, 1.0))
    learned, random_return = float(greedy["test_return"]), float(rand["test_return"])
    print(f"final policy {learned:.2f} (win rate {float(greedy['test_win_rate']):.3f}) "
          f"against random {random_return:.2f} on {JUDGE_EPISODES} episodes")
    assert learned >= random_return + 1.5 and learned >= 1.5 * random_return, (learned, random_return)


def test_loggers_have_every_row_of_both_sessions(local_run):
    run = local_run.run
    rows = [json.loads(line) for line in (run / "curves.jsonl").read_text().splitlines() if line.strip()]
    assert {r["kind"] for r in rows} == {"train", "test"}
    assert any("policy_lag_mean" in r for r in rows), "no train row of the distributed driver"
    # One W&B run per session, from the driver alone (no role logs to it), with every row.
    wb = wandb_offline_runs(run)
    assert [r["name"] for r in wb] == [run.name, f"{run.name}-session2"]
    assert all(r["exited"] for r in wb)
    assert_logged(run, rows, [r["history"] for r in wb])
    prov = json.loads((run / "provenance.json").read_text())
    after = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    assert prov["git"]["commit"] in (local_run.rev_before, after.strip())
    assert prov["mode"] == "local" and prov["session"] == 2
    assert [p["session"] for p in prov["previous"]] == [1] and "--mode local" in prov["previous"][0]["command"]
    assert wb[0]["config"]["provenance"]["git"]["commit"] == prov["git"]["commit"]


@pytest.mark.prometheus
def test_prometheus_scrapes_every_role_and_every_dashboard_query_has_data(local_run, prometheus_server):
    if prometheus_server is None:
        pytest.skip("NOT RUN: no prometheus server (listed in the session's NOT RUN report)")
    from services.observe import metrics as M

    seen = local_run.prom
    assert local_run.prom_error is None, local_run.prom_error + (
        "\nqueries without data:\n" + "\n".join(f"{k}: {v}" for k, v in seen.get("empty", {}).items()))
    groups = seen["groups"]
    labels = groups[0]["labels"]
    # Every role announces its own exporter, all with the run's four labels.
    assert all(g["labels"] == labels for g in groups) and set(labels) == set(M.LABELS)
    assert labels["algorithm"] == "dec_adqn" and labels["environment"] == "smax-3m"  # curves.env_label
    assert len({t for g in groups for t in g["targets"]}) == len(groups) >= len(ROLES)  # one port per process
    boards = dashboards()
    assert set(boards) == {"decadqn-training.json", "decadqn-replay.json"}
    assert sum(len(panel_queries(b)) for b in boards.values()) >= 30
    assert seen["empty"] == {}
    # Each counter has one owner: the learner's updates are not also counted by the driver.
    assert len(seen["update_owners"]) == 1
    # After Ctrl-C the lingering exporters gave the summary's final numbers.
    first = local_run.first
    assert seen["final"]["updates"] == first["grad_steps"]
    assert seen["final"]["test_return"] == pytest.approx(first["final_test_return"], abs=1e-6)
