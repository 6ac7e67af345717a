"""The driver of a distributed run, shared by local and cluster mode.

It starts the roles (registry, replay, learner, K actors, evaluator), then polls them:
their counters drive the progress bar, the actors' episode statistics and the learner's
update metrics become the same `train` curve rows as the fused trainer writes (through the
core's `train_row`), the evaluator's tests become `test` rows. At the end, or on Ctrl-C,
it stops the actors, checkpoints learner and replay, and writes the summary.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, field
import json
import logging
import os
from pathlib import Path
import secrets
import signal
import threading
import time
import traceback

import ray

from decadqn_core import config as C
from decadqn_core.curves import RunDir, train_row
from decadqn_core.progress import bar as progress_bar
from decadqn_core.rollout import final_test_summary
from services import run_config as RC
from services.launch.insert_accounts import InsertAccounts
from services.launch.stop_signals import StopSignalHandler
from services.roles import ray_roles

log = logging.getLogger("decadqn.driver")

RUN_FILE = "run.json"
TOKEN_FILE = "token"
REGISTRY_STATE = "registry.json"
# `ray job stop` SIGKILLs a job's driver RAY_JOB_STOP_WAIT_TIME_S after its SIGTERM; below
# this the driver warns that its stop (final test, checkpoints) may be cut short.
JOB_STOP_GRACE_MIN_S = 60


class RoleFailed(RuntimeError):
    pass


def run_token(run: RunDir, sc: RC.ServicesConfig) -> str:
    """The bearer token of the run's services: from services.token_file, else one made for
    this run and kept (0600) in the run directory, so a resumed run uses the same."""
    from services.rpc import grpc_common

    if sc.token_file:
        return grpc_common.load_token(sc.token_file)
    path = run.path / TOKEN_FILE
    if path.exists():
        return path.read_text().strip()
    token = secrets.token_urlsafe(32)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token)
    return token


def _file_logger(run: RunDir) -> None:
    path = run.path / "logs" / "driver.log"
    path.parent.mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter("%(asctime)s driver %(levelname)s %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)


@dataclass
class Poller:
    """At most one outstanding poll per role, so a role that Ray is restarting (its calls
    wait) never piles up requests or blocks the driver."""
    name: str
    handle: object
    ref: object = None
    status: dict = field(default_factory=dict)
    failures: int = 0
    last_error: str | None = None
    nodes: list = field(default_factory=list)  # the nodes it ran on, in order (a restart may move it)

    def collect(self):
        """The role's answer if the last poll finished, else None; a new poll is sent. A
        poll that failed with the actor (crashed, restarting, or dead for good) keeps its
        error as the role's last; RestartWatch decides when that fails the run."""
        answer = None
        if self.ref is not None:
            ready, _ = ray.wait([self.ref], timeout=0)
            if not ready:
                return None
            try:
                answer = ray.get(self.ref)
                self.status = answer["status"]
                node = self.status.get("node")
                if node and (not self.nodes or self.nodes[-1] != node):
                    self.nodes.append(node)
            except ray.exceptions.RayActorError as err:
                self.failures += 1
                self.last_error = str(err)
                log.warning("%s: %s", self.name, str(err).splitlines()[0])
                if _dead_for_good(self.handle):
                    raise RoleFailed(f"{self.name} is dead and Ray will not restart it "
                                     f"(services.max_restarts); its last error:\n{self.last_error}") from None
        self.ref = self.handle.poll.remote()
        return answer


def _dead_for_good(handle) -> bool:
    """Whether Ray has given up on the actor (state DEAD, not RESTARTING)."""
    try:
        from ray._private.state import actors

        return actors(handle._actor_id.hex()).get("State") == "DEAD"
    except Exception:  # noqa: BLE001 - a private API: without it only the restart window applies
        return False


class RestartWatch:
    """Fails the run when a role starts more than `limit` times within `window_s` seconds:
    a role that crashes as it starts (a bad checkpoint, a port it cannot bind) would
    otherwise be restarted by Ray for ever while the run makes no progress. Counts come
    from the registry, which every role tells when it starts."""

    def __init__(self, limit: int, window_s: float):
        self.limit, self.window_s = limit, window_s
        self._seen: dict[str, int] = {}
        self._times: dict[str, collections.deque] = {}

    def update(self, starts: dict[str, int], now: float) -> list[tuple[str, int]]:
        """(role, restarts within the window) for each role over the limit."""
        over = []
        for name, count in starts.items():
            times = self._times.setdefault(name, collections.deque())
            times.extend([now] * max(0, count - self._seen.get(name, 1)))
            self._seen[name] = max(count, self._seen.get(name, 1))
            while times and times[0] < now - self.window_s:
                times.popleft()
            if self.limit >= 0 and len(times) > self.limit:
                over.append((name, len(times)))
        return over


class DistributedRun:
    def __init__(self, cfg: C.Config, run: RunDir, *, mode: str, namespace: str,
                 placement: "Placement | None" = None, progress: bool | None = None,
                 hold_at_env_steps: int | None = None):
        self.cfg, self.run, self.mode, self.namespace = cfg, run, mode, namespace
        self.hold_at_env_steps = hold_at_env_steps
        self.sc = RC.parse(cfg)
        self.placement = placement
        self.progress = cfg.run.progress_bar if progress is None else progress
        self.token = run_token(run, self.sc)
        self.registry = None
        self.replay = None
        self.learner = None
        self.actors: list = []
        self.evaluator = None
        self.pollers: dict[str, Poller] = {}
        self._restarts = RestartWatch(self.sc.restart_limit, self.sc.restart_window_s)
        self.tests: list[dict] = []
        self._held_logged = False
        self._pending = {"rollouts": [], "updates": {}}
        self.inserts = InsertAccounts()
        self._last_eps = float(self.cfg.train.eps_start)
        self.metrics = None
        self._lag_sum, self._lag_n = 0.0, 0
        self._unlagged: list[dict] = []
        self._learner_progress: list = []
        # Gradient steps whose metrics have reached the driver: a curve row's count. The
        # learner's status counts a group of updates from its dispatch, before its metrics are
        # drained, so a row counted from the status could claim updates whose loss came a row
        # later (ci31: the 28672 row at 20 updates without a loss, its loss in the next row).
        self._drained_grad_steps = 0
        _file_logger(run)

    # -- start ---------------------------------------------------------------------
    def _opts(self, role: str) -> dict:
        return self.placement.options(role) if self.placement is not None else {}

    def start(self) -> None:
        from decadqn_core.envs import make_env
        from decadqn_core.update import build, critic_hidden_size
        from services.roles.specs import table_spec

        cfg, sc, t = self.cfg, self.sc, self.cfg.train
        env = make_env(cfg.env)
        spec = table_spec(cfg, env.spec, critic_hidden_size(build(cfg, env.spec)))
        common = dict(namespace=self.namespace, mode=self.mode, token=self.token, run_dir=str(self.run.path))
        # The registry's state lives for one session (a resumed run starts its budget from replay).
        state = self.run.path / REGISTRY_STATE
        state.unlink(missing_ok=True)
        self.registry = ray_roles.start_registry(self.namespace, self._opts("registry"), str(state),
                                                 niceness=sc.role_niceness)
        try:
            log.info("registry on node %s", ray.get(self.registry.node.remote(), timeout=300))
        except ray.exceptions.GetTimeoutError:  # a loaded machine: the roles wait for it as before
            log.warning("registry: not placed after 300 s; starting the roles")
        if sc.replay_address:
            from services.replay.client import ReplayClient

            with ReplayClient(sc.replay_address, token=self.token, timeout=sc.connect_timeout_s,
                              **RC.client_tls(sc)) as client:
                ray.get(self.registry.init_claims.remote(int(client.info().inserts)))
            ray.get(self.registry.set.remote("replay", sc.replay_address))
        else:
            self.replay = ray_roles.start_replay_role(cfg, spec.to_dicts(), num_cpus=sc.cpus.replay,
                                                      max_restarts=sc.max_restarts, options=self._opts("replay"),
                                                      **common)
            # Constructing it binds and registers the server: wait, so that a bad bind fails here.
            ray.get(self.replay.poll.remote(), timeout=120)
            self.pollers["replay"] = Poller("replay", self.replay)
        self.learner = ray_roles.start_loop_role("learner", cfg, num_cpus=sc.cpus.learner,
                                                 max_restarts=sc.max_restarts, options=self._opts("learner"),
                                                 **common)
        self.pollers["learner"] = Poller("learner", self.learner)
        for i in range(sc.num_actors):
            a = ray_roles.start_loop_role("actor", cfg, index=i, num_cpus=sc.cpus.actor,
                                          max_restarts=sc.max_restarts, options=self._opts(f"actor{i}"), **common)
            self.actors.append(a)
            self.pollers[f"actor{i}"] = Poller(f"actor{i}", a)
        if t.test_interval > 0:
            self.evaluator = ray_roles.start_loop_role("evaluator", cfg, num_cpus=sc.cpus.evaluator,
                                                       max_restarts=sc.max_restarts,
                                                       options=self._opts("evaluator"),
                                                       next_test=self._next_test(), **common)
            self.pollers["evaluator"] = Poller("evaluator", self.evaluator)
        log.info("started %d actors, namespace %s", sc.num_actors, self.namespace)
        if self.hold_at_env_steps is not None:
            self.hold(self.hold_at_env_steps)

    # -- hold ----------------------------------------------------------------------
    def hold(self, env_steps: int, quiet: bool = False) -> None:
        """Let the actors take no rollout that would end past `env_steps` until release():
        the run stays in flight at a known point (learner, evaluator and services go on).
        quiet: a hold moved on every poll of a wait (a test's leash) logs at debug and does
        not announce each arrival at it, which would bury the log's tail."""
        if not quiet:
            self._held_logged = False
        ray.get(self.registry.hold.remote(env_steps // self.cfg.train.num_steps), timeout=60)
        (log.debug if quiet else log.info)(
            "hold: no rollouts past %d env steps until released (Ctrl-C stops the run there)", env_steps)

    def release(self) -> None:
        ray.get(self.registry.hold.remote(None), timeout=60)
        log.info("hold released")

    def claimed_env_steps(self) -> int:
        """Env steps the actors have claimed (taken or under way)."""
        return int(ray.get(self.registry.claimed.remote(), timeout=60)) * self.cfg.train.num_steps

    def held(self) -> bool:
        """Whether an actor is waiting at the hold now."""
        return bool(ray.get(self.registry.held.remote(), timeout=60))

    def _next_test(self) -> int:
        tests = [r for r in self.run.read_curves() if r.get("kind") == "test"]
        if not tests:
            return 0
        interval = self.cfg.train.test_interval
        return (tests[-1]["env_steps"] // interval + 1) * interval

    def _next_log(self) -> int:
        rows = [r for r in self.run.read_curves() if r.get("kind") == "train"]
        every = self._log_every()
        return (rows[-1]["env_steps"] // every + 1) * every if rows else every

    def _log_every(self) -> int:
        # The fused trainer writes a row per chunk of log_interval // steps_per_iteration iterations.
        t = self.cfg.train
        per_it = t.num_envs * t.num_steps
        return max(1, t.log_interval // per_it) * per_it

    # -- poll ----------------------------------------------------------------------
    def _check_restarts(self) -> None:
        try:
            starts = ray.get(self.registry.starts.remote(), timeout=60)
        except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError) as err:
            # The registry itself restarting (its node lost): it reads its state back; check next poll.
            log.warning("registry: %s", str(err).splitlines()[0])
            return
        for name, count in self._restarts.update(starts, time.monotonic()):
            p = self.pollers.get(name)
            last = (p.last_error if p is not None else None) or "(no error reached the driver)"
            raise RoleFailed(f"{name} restarted {count} times within {self.sc.restart_window_s:g}s "
                             f"(services.restart_limit={self.sc.restart_limit}); its last error:\n{last}")

    def _collect(self) -> None:
        self._check_restarts()
        for name, p in self.pollers.items():
            answer = p.collect()
            if answer is None:
                continue
            st = answer["status"]
            if st.get("error"):
                raise RoleFailed(f"{name} failed:\n{st['error']}")
            data = answer["data"]
            if name.startswith("actor"):
                self.inserts.note(st)
            if name.startswith("actor") and data:
                self._pending["rollouts"] += data
                self._unlagged += data
            elif name == "learner":
                self._take_learner(st, data)
            elif name == "evaluator" and data:
                for row in data:
                    self._log_test(row)
        self._policy_lag()

    def _take_learner(self, status: dict, data: dict | None) -> None:
        """A learner poll: its drained update metrics wait for the next row, and the row's
        gradient-step count moves with them (its progress trace), not with the status."""
        if status.get("restored"):
            # A resumed or restarted learner's rows go on from its restored count.
            self._drained_grad_steps = max(self._drained_grad_steps, int(status["restored"]["grad_steps"]))
        if not data:
            return
        progress = data.pop("_progress").tolist()
        self._learner_progress += progress
        if progress:
            self._drained_grad_steps = max(self._drained_grad_steps, int(progress[-1][1]))
        for k, v in data.items():
            self._pending["updates"].setdefault(k, []).append(v)

    def _policy_lag(self) -> None:
        """Updates the learner had made when a rollout ran, beyond the version it acted
        with: the learner's (time, grad_steps) trace interpolated at the rollout's time."""
        import numpy as np

        trace = self._learner_progress
        if not trace:
            return
        times, steps = np.asarray(trace).T
        ready = [r for r in self._unlagged if r["time"] <= times[-1]]
        self._unlagged = [r for r in self._unlagged if r["time"] > times[-1]]
        for r in ready:
            # Before the trace starts the learner had not moved: no lag.
            learner_steps = np.interp(r["time"], times, steps, left=r["param_version"])
            r["policy_lag"] = max(0.0, float(learner_steps) - r["param_version"])
            self._lag_sum += r["policy_lag"]
            self._lag_n += 1
        if ready and self.metrics is not None:
            # Exported as soon as it is known, not with the rollouts' train row: rollouts that
            # ran before the learner's first report (a held run's actors can take all their
            # steps before it) are lagged only after their row was logged, and the gauge
            # would have had no value at all.
            self.metrics.set_staleness(float(np.mean([r["policy_lag"] for r in ready])))
        self._learner_progress = trace[-64:]

    def _log_test(self, row: dict) -> None:
        self.tests.append(row)
        self._log(row)

    def _log(self, row: dict) -> None:
        """A curve row into the run directory (and its loggers) and, when enabled, the run's
        Prometheus metrics."""
        self.run.log(row)
        if getattr(self, "_rows_to_stdout", False):
            print(row_line(row), flush=True)
        if self.metrics is not None:
            # The parameter version is the learner's and the actors' to export; the
            # staleness is set where the rollouts' lags are known (_policy_lag).
            self.metrics.observe_row(row)

    def env_steps(self) -> int:
        t = self.cfg.train
        counts = [self.pollers["learner"].status.get("env_steps", 0)]
        counts += [p.status.get("global_inserts", 0) * t.num_steps for n, p in self.pollers.items()
                   if n.startswith("actor")]
        if "replay" in self.pollers:
            counts.append(self.pollers["replay"].status.get("inserts", 0) * t.num_steps)
        return max(counts)

    def _train_row(self, env_steps: int, sps: float) -> dict | None:
        import numpy as np

        # Actors report in their own order: sort by step so that `eps` is the latest one's.
        rollouts = sorted(self._pending["rollouts"], key=lambda r: r["env_step"])
        if not rollouts and not self._pending["updates"]:
            return None
        if rollouts:
            self._last_eps = rollouts[-1]["eps"]
        # Updates that came after the last rollout was logged (the learner's last ones, at
        # the stop) still make a row: the curve ends at the learner's final count.
        stand_in = {"episodes": 0.0, "return_sum": 0.0, "shaped_return_sum": 0.0, "won_sum": 0.0,
                    "eps": self._last_eps}
        m = {k: np.array([r[k] for r in rollouts] if rollouts else [stand_in[k]])
             for k in ("episodes", "return_sum", "shaped_return_sum", "won_sum", "eps")}
        ups = {k: np.concatenate(v) for k, v in self._pending["updates"].items()}
        if ups:
            m.update(ups)
            m["learned"] = np.ones(len(ups["loss"]))
        ls = self.pollers["learner"].status
        row = train_row(m, env_steps, self._drained_grad_steps, sps)
        row["param_version_mean"] = float(np.mean([r["param_version"] for r in rollouts])) if rollouts else None
        lags = [r["policy_lag"] for r in rollouts if "policy_lag" in r]
        row["policy_lag_mean"] = float(np.mean(lags)) if lags else None
        row["sample_age_mean"] = ls.get("staleness_mean")
        row["learner_wait_frac"] = _frac(ls.get("wait_s", 0.0), ls.get("busy_s", 0.0))
        self._pending = {"rollouts": [], "updates": {}}
        return row

    # -- run -----------------------------------------------------------------------
    def train(self) -> dict:
        """The run's provenance and loggers (cfg.logging) come from the driver alone, and are
        closed however training ends: done, Ctrl-C, a failed role or a failed driver."""
        self.run.begin(self.cfg, self.mode)
        grace = job_stop_grace(os.environ)
        if grace is not None:
            short = grace < JOB_STOP_GRACE_MIN_S
            (log.warning if short else log.info)(
                "a Ray job: `ray job stop` SIGKILLs this driver %d s after its SIGTERM (RAY_JOB_STOP_WAIT_TIME_S)%s",
                grace, "; its stop (final test, checkpoints) may not finish in that time: submit with "
                "--runtime-env deploy/ray/runtime_env.yaml, which sets 600" if short else "")
        try:
            with _StopSignals() as self._signals:
                return self._train()
        finally:
            self.run.end()

    def _train(self) -> dict:
        cfg, sc, t = self.cfg, self.sc, self.cfg.train
        total = RC.total_inserts(cfg) * t.num_steps
        bar = None
        started = time.perf_counter()
        interrupted, failure, raise_after = False, None, None
        next_log = self._next_log()
        last_t, last_steps, last_grad = started, None, None
        recent = collections.deque(maxlen=16)  # (time, env steps) of the last polls: the bar's rate
        last_ret = None
        done_at = done_steps = None
        from services.observe import metrics as M

        self.metrics = M.serve_run_metrics(cfg, self.run.path.name, role="driver")
        try:
            self.start()
            bar = progress_bar(total, self.progress)
            self._rows_to_stdout = bar is None  # a job's log (no terminal): the rows, one line each
            self._signals.deferred = True
            while True:
                self._signals.check()
                time.sleep(sc.poll_interval_s)
                self._signals.check()
                self._collect()
                steps = self.env_steps()
                ls = self.pollers["learner"].status
                grad = int(ls.get("grad_steps", 0))
                now = time.perf_counter()
                recent.append((now, steps))
                if last_steps is None:
                    last_steps, last_grad = steps, grad
                if steps >= next_log:
                    row = self._train_row(steps, (steps - last_steps) / max(now - last_t, 1e-9))
                    if row is not None:
                        row["updates_per_s"] = (grad - last_grad) / max(now - last_t, 1e-9)
                        self._log(row)
                        last_ret = row.get("train_return", last_ret)
                        last_t, last_steps, last_grad = now, steps, grad
                        next_log = (steps // self._log_every() + 1) * self._log_every()
                if bar is not None:
                    bar.n = min(steps, total)
                    (t0, s0), (t1, s1) = recent[0], recent[-1]
                    post = {"upd": grad, "sps": int((s1 - s0) / (t1 - t0)) if t1 > t0 else 0}
                    rets = [r for r in self._pending["rollouts"] if r["episodes"] > 0]
                    if rets:
                        last_ret = sum(r["return_sum"] for r in rets) / sum(r["episodes"] for r in rets)
                    if last_ret is not None:
                        post["ret"] = round(last_ret, 2)
                    if self.tests:
                        post["test"] = round(self.tests[-1]["test_return"], 2)
                    bar.set_postfix(post)
                    bar.refresh()
                if self.hold_at_env_steps is not None and not self._held_logged and self.held():
                    self._held_logged = True
                    claimed = self.claimed_env_steps()
                    print(f"held at {claimed} env steps (--hold-at-env-steps {self.hold_at_env_steps}): "
                          "Ctrl-C checkpoints and stops the run", flush=True)
                    log.info("held at %d env steps", claimed)
                if ls.get("done"):
                    # Let the actors insert the run's last claimed rollouts too (the limiter
                    # admits them), unless they stop making progress.
                    acting = [p for n, p in self.pollers.items() if n.startswith("actor")
                              and not p.status.get("finished")]
                    if done_at is None:
                        done_at, done_steps = now, steps
                    if steps != done_steps:
                        done_at, done_steps = now, steps
                    if not acting or now - done_at > 30:
                        break
        except KeyboardInterrupt:
            interrupted = True
            log.warning("%s: checkpointing and stopping every role", self._signals.name())
        except RoleFailed as err:
            failure = str(err)
            log.error("%s", failure)
        except Exception as err:  # noqa: BLE001 - the driver itself failed: still stop and checkpoint every role
            failure = f"driver: {traceback.format_exc()}"
            log.error("%s", failure)
            raise_after = err
        finally:
            if bar is not None:
                bar.close()
        summary = self.shutdown(interrupted=interrupted, failure=failure, started=started)
        if raise_after is not None:
            raise raise_after
        if failure:
            raise RoleFailed(failure)
        return summary

    def shutdown(self, *, interrupted: bool, failure: str | None, started: float) -> dict:
        """Stop actors first (their last inserts land or are dropped whole), then test with
        the final parameters, then checkpoint and stop learner and replay."""
        t = self.cfg.train
        log.info("shutdown: stopping %d actors", len(self.actors))
        stops = [a.stop.remote(30.0) for a in self.actors]
        for ref in stops:
            try:
                answer = ray.get(ref, timeout=90)
                self._pending["rollouts"] += answer["data"] or []
                self.inserts.note(answer["status"])
            except ray.exceptions.RayError as err:
                log.warning("actor stop: %s", err)
        steps = self.env_steps()
        baseline: dict = {}
        if self.evaluator is not None and not failure:
            log.info("shutdown: final test at %d env steps", steps)
            try:
                rows = ray.get(self.evaluator.poll.remote(), timeout=60)["data"]
                for row in rows:
                    self._log_test(row)
                if not interrupted or not self.tests or self.tests[-1]["env_steps"] < steps:
                    self._log_test(ray.get(self.evaluator.call.remote("final_test", steps), timeout=300))
                baseline = ray.get(self.evaluator.call.remote("random_baseline", steps), timeout=300)
            except (ray.exceptions.RayError, RuntimeError) as err:  # RayTaskError too: a role that raised
                log.warning("final test: %s", err)
        learner_status = self.pollers["learner"].status if "learner" in self.pollers else {}
        if self.learner is not None:
            log.info("shutdown: stopping and checkpointing the learner")
            try:
                answer = ray.get(self.learner.stop.remote(120.0), timeout=180)
                learner_status = answer["status"]
                self._take_learner(learner_status, answer["data"])
            except ray.exceptions.RayError as err:
                log.warning("learner stop: %s", err)
        row = self._train_row(steps, 0.0)
        if row is not None:
            self._log(row)
        if self.evaluator is not None:
            try:
                ray.get(self.evaluator.stop.remote(30.0), timeout=60)
            except ray.exceptions.RayError as err:
                log.warning("evaluator stop: %s", err)
        replay_status = {}
        if self.replay is not None:
            log.info("shutdown: stopping and checkpointing replay")
            try:
                replay_status = ray.get(self.replay.stop.remote(), timeout=120)["status"]
            except ray.exceptions.RayError as err:
                log.warning("replay stop: %s", err)
        starts = {}
        if self.registry is not None:
            try:
                # Asked again while Ray restarts a registry whose node was lost.
                starts = ray_roles.ask_registry(self.registry.starts.remote, 120)
                # The env steps the actors took: a crash may have lost some of their sequences.
                steps = max(steps, ray_roles.ask_registry(self.registry.claimed.remote, 120) * t.num_steps)
            except ray.exceptions.RayError:
                pass
        elapsed = time.perf_counter() - started
        final = self.tests[-1] if self.tests else {}
        grad = int(learner_status.get("grad_steps", 0))
        summary = {
            "mode": self.mode, "env_steps": steps, "grad_steps": grad, "wall_s": elapsed,
            "env_steps_per_s": steps / elapsed if elapsed else None,
            **final_test_summary(final, baseline, t.test_eps),
            "num_actors": self.sc.num_actors, "learner_wait_frac": _frac(learner_status.get("wait_s", 0.0),
                                                                         learner_status.get("busy_s", 0.0)),
            "policy_lag_mean": self._lag_sum / self._lag_n if self._lag_n else None,
            "sample_age_mean": learner_status.get("staleness_mean"),
            "sample_age_max": learner_status.get("staleness_max"),
            "target_grad_steps": learner_status.get("target"), "completed": bool(learner_status.get("done")),
            "interrupted": interrupted, "failure": failure, "role_starts": starts,
            "role_nodes": {name: p.nodes for name, p in self.pollers.items()},
            "learner_checkpoint": learner_status.get("last_checkpoint"),
            "replay": {k: replay_status.get(k) for k in ("size", "inserts", "samples")} if replay_status else None,
            "inserts": self.inserts.summary(replay_status.get("writers", {})) if replay_status else None,
            # Empty: replay's last checkpoint holds everything it stored. Otherwise what was
            # acknowledged since its previous checkpoint is only in the writers' resend buffers.
            "replay_final_checkpoint_errors": replay_status.get("final_checkpoint_errors") if replay_status else None,
        }
        if summary["replay_final_checkpoint_errors"]:
            log.error("shutdown: replay stopped without its final checkpoint: %s",
                      summary["replay_final_checkpoint_errors"])
        self.run.write_summary(summary)
        log.info("shutdown: summary written after %.0f s", elapsed)
        if self.metrics is not None:
            signals = getattr(self, "_signals", None)
            if signals is not None and self.metrics.config.linger_s > 0:
                log.info("metrics linger %.0f s for a last scrape (Ctrl-C or SIGTERM ends it)",
                         self.metrics.config.linger_s)
                signals.lingering = self.metrics.linger_ended
            self.metrics.close()
        return summary


def job_stop_grace(environ) -> int | None:
    """The seconds `ray job stop` leaves this driver between SIGTERM and SIGKILL when it runs
    as a Ray job, else None. The job's supervisor reads RAY_JOB_STOP_WAIT_TIME_S (Ray's
    default 3) from its environment, the job's runtime env, which the driver inherits; a job's
    driver has Ray's RAY_JOB_CONFIG_JSON_ENV_VAR."""
    if "RAY_JOB_CONFIG_JSON_ENV_VAR" not in environ:
        return None
    try:
        return int(environ.get("RAY_JOB_STOP_WAIT_TIME_S", 3))
    except ValueError:
        return 0  # Ray's supervisor fails on it, and the stop is a SIGKILL at best


class _StopSignals(StopSignalHandler):
    """Ctrl-C (SIGINT) and SIGTERM (`kill`, `ray job stop`, a scheduler's preemption) stop
    the run gracefully: every role checkpoints, the summary is written.

    While the roles start, a signal interrupts at once. Once the poll loop runs it only
    records the signal, and the loop stops at the top of its next iteration: an exception
    raised at an arbitrary point could tear a line of curves.jsonl or lose a log line.
    While the stop runs, a second Ctrl-C forces the exit (as a terminal user expects);
    further SIGTERMs are ignored (SIGKILL still ends the process). Once the run is stopped
    and its summary written, a signal ends the metrics linger (services.metrics.linger_s)."""

    def __init__(self):
        self.received: int | None = None
        self.deferred = False
        self.lingering: threading.Event | None = None

    def _handler(self, signum, frame):
        if self.lingering is not None:
            self.lingering.set()
            return
        if self.received is None:
            self.received = signum
            if not self.deferred:
                raise KeyboardInterrupt
        elif signum == signal.SIGINT:
            raise KeyboardInterrupt

    def check(self) -> None:
        """At a safe point of the loop: stop if a signal came."""
        if self.received is not None:
            raise KeyboardInterrupt

    def name(self) -> str:
        return {signal.SIGTERM: "SIGTERM"}.get(self.received, "interrupted (Ctrl-C)")



def row_line(row: dict) -> str:
    """One curve row as a log line (`ray job logs` of a run without a progress bar)."""
    def f(key, name=None, fmt="{:.3g}"):
        v = row.get(key)
        return f" {name or key} " + fmt.format(v) if isinstance(v, (int, float)) else ""

    if row.get("kind") == "test":
        return f"test at {row['env_steps']} env steps:" + f("test_return", "return") + f("test_win_rate", "win rate")
    return (f"train at {row.get('env_steps')} env steps, {row.get('grad_steps')} updates:"
            + f("train_return", "return") + f("train_win_rate", "win rate") + f("loss") + f("eps")
            + f("env_steps_per_s", "env steps/s", "{:.0f}"))


def _frac(wait: float, busy: float) -> float | None:
    return wait / (wait + busy) if wait + busy > 0 else None


def write_run_file(run: RunDir, mode: str) -> dict:
    path = run.path / RUN_FILE
    info = json.loads(path.read_text()) if path.exists() else {"mode": mode, "created_unix": time.time(), "sessions": 0}
    info["sessions"] += 1
    info["mode"] = mode
    run.write_atomic(RUN_FILE, json.dumps(info, indent=2))
    return info


def read_run_file(path: str | Path) -> dict:
    p = Path(path) / RUN_FILE
    if not p.exists():
        raise C.ConfigError(f"--resume {path}: no {RUN_FILE}; only local and cluster runs can be resumed")
    return json.loads(p.read_text())


class Placement:
    """Ray options per role: its bundle of a placement group (cluster mode)."""

    def __init__(self, index: dict[str, tuple[object, int]]):
        self.index = index

    def options(self, role: str) -> dict:
        from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

        if role not in self.index:
            return {}
        pg, bundle = self.index[role]
        return {"scheduling_strategy": PlacementGroupSchedulingStrategy(
            placement_group=pg, placement_group_bundle_index=bundle)}
