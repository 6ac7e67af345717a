"""The learner role: replay batches into the fused trainer's update, parameters out.

LearnerCore holds what is pure JAX (networks, TrainState, RNG, the jitted update, its
checkpoints), so the equivalence with the fused trainer is tested without any service.
It applies `learner.update` in groups of `num_epochs` batches exactly as the fused trainer
does per iteration: one `lax.scan` over the group where the fused trainer loops
(`decadqn_core.fused.scans`), else one top-level jitted call per batch (XLA:CPU runs
convolution gradients nested in a loop several times slower).
Either way both modes run the same program on the same batches, so they give the same
numbers bit for bit. Target networks follow inside `update` (every target_update_interval
* num_epochs gradient steps).

LearnerLoop adds the services: a prefetching sample stream from replay, the
ParameterService it publishes to, periodic checkpoints, and the counters the driver reads.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
import queue
import threading
import time

import grpc
import jax
import jax.numpy as jnp
import numpy as np
import yaml

from decadqn_core import config as C
from decadqn_core.envs import make_env
from decadqn_core.fused import scans
from decadqn_core.update import build
from decadqn_files.fence import Fence, FencedError
from services import run_config as RC
from services.params.server import ParameterServer
from services.replay.client import ReplayClient
from services.roles import checkpoint as ckpt
from services.roles.role_base import Worker, role_logger
from services.rpc import grpc_common

# With every sequence of the run in replay, this long without a batch means the rate
# limiter will admit none (samples and inserts are both final).
STARVED_AFTER_S = 10.0


def update_many(learner):
    """update(state, batch, key) scanned over stacked batches [G, B, ...] and keys [G]."""

    def run(state, batches, keys):
        return jax.lax.scan(lambda s, bk: learner.update(s, bk[0], bk[1]), state, (batches, keys))

    return run


class LearnerCore:
    def __init__(self, cfg: C.Config):
        self.cfg = cfg
        self.env_spec = make_env(cfg.env).spec
        self.learner = build(cfg, self.env_spec)
        self.group = cfg.train.num_epochs
        # The fused trainer's split of the seed, so both modes start from the same parameters.
        k_train, _k_env, k_run = jax.random.split(jax.random.PRNGKey(cfg.train.seed), 3)
        self.state = self._own(self.learner.init(k_train))
        self.key = k_run
        self.counters = {"grad_steps": 0, "sequences": 0, "staleness_sum": 0, "staleness_max": 0,
                         "restores": 0}
        self.restored: dict | None = None
        self.scan_group = scans(cfg, self.env_spec)
        if self.scan_group:
            self._update = jax.jit(update_many(self.learner), donate_argnums=0)
        else:
            self._update = jax.jit(self.learner.update, donate_argnums=0)

    @staticmethod
    def _own(tree):
        # Donated buffers must not alias (e.g. target = copy of params made lazily).
        return jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), tree)

    @property
    def grad_steps(self) -> int:
        return self.counters["grad_steps"]

    @property
    def sample_age_mean(self) -> float | None:
        """Mean age, in updates, of the parameters behind the sequences sampled so far."""
        seqs = self.counters["sequences"]
        return self.counters["staleness_sum"] / seqs if seqs else None

    def step(self, batches: list[dict]) -> dict:
        """One group of updates, one per batch (dicts of [B, ...] arrays); returns the
        metrics stacked [G, ...]."""
        g = len(batches)
        self.key, k = jax.random.split(self.key)
        keys = [jax.random.split(kk)[1] for kk in jax.random.split(k, g)]
        versions = np.stack([np.asarray(b["param_version"]) for b in batches])
        if self.scan_group:
            stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *batches)
            self.state, metrics = self._update(self.state, stacked, jnp.stack(keys))
        else:
            per_batch = []
            for batch, key in zip(batches, keys):
                self.state, m = self._update(self.state, batch, key)
                per_batch.append(m)
            metrics = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *per_batch)
        staleness = self.counters["grad_steps"] + np.arange(g)[:, None] - versions
        self.counters["grad_steps"] += g
        self.counters["sequences"] += int(versions.size)
        self.counters["staleness_sum"] += int(staleness.sum())
        self.counters["staleness_max"] = max(self.counters["staleness_max"], int(staleness.max()))
        return metrics

    def agent_params(self) -> dict:
        return jax.device_get(self.state.params["agent"])

    # -- checkpoints ---------------------------------------------------------------
    def save(self, directory, keep: int = 2, fence: Fence | None = None) -> Path:
        config_yaml = yaml.safe_dump(C.to_dict(self.cfg), sort_keys=False)
        return ckpt.save(directory, self.state, self.key, self.counters, config_yaml, keep, fence)

    def restore(self, directory) -> Path | None:
        found = ckpt.load_latest(directory, jax.device_get(self.state))
        if found is None:
            return None
        train, key, counters, _config, path = found
        self.state = self._own(train)
        self.key = jnp.asarray(key, dtype=jnp.uint32)
        self.counters.update(counters)
        self.counters["restores"] = self.counters.get("restores", 0) + 1
        self.restored = {"path": str(path), "grad_steps": self.counters["grad_steps"],
                         "digest": ckpt.digest((self.state, self.key))}
        if int(self.state.grad_steps) != self.counters["grad_steps"]:
            raise ckpt.CheckpointError(f"{path}: counters say {self.counters['grad_steps']} gradient steps, "
                                       f"the train state {int(self.state.grad_steps)}")
        return path


class BatchStream:
    """Groups of `group` replay batches, put on device by a background thread, `depth`
    groups ahead. Reconnects (re-resolving the address) when replay goes away.

    A replay that comes back restored from its checkpoint counts the samples of that
    checkpoint, which include batches drawn after it was written or lost in flight with the
    crash: on_new_server(sequences) then sets its count to what this learner has taken
    (`applied_before` updates when the stream began, plus every batch received since, all of
    which it applies), so the run still makes exactly its updates."""

    def __init__(self, resolve, token: str | None, batch_size: int, group: int, prefetch: int, depth: int,
                 reconnect_timeout_s: float, connect_timeout_s: float, log, tls: dict | None = None,
                 applied_before: int = 0, on_new_server=None):
        self._applied_before, self._on_new_server = applied_before, on_new_server
        self.received = 0
        self._server_id: str | None = None
        self._resolve, self._token, self._tls = resolve, token, tls or {}
        self.batch_size, self.group, self.prefetch = batch_size, group, prefetch
        self._reconnect_timeout, self._connect_timeout = reconnect_timeout_s, connect_timeout_s
        self.log = log
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._iterator = None
        self.reconnects = 0
        self._thread = threading.Thread(target=self._run, name="learner-batches", daemon=True)
        self._thread.start()

    def get(self, timeout: float):
        """The next group (a list of dicts of device arrays [B, ...]) or None after `timeout`."""
        try:
            item = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        if isinstance(item, BaseException):
            raise item
        return item

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.2)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        pending: list = []
        down_since = None
        while not self._stop.is_set():
            try:
                client = ReplayClient(self._resolve(), token=self._token, timeout=self._connect_timeout, **self._tls)
                self._meet(client)
                # A batch may wait for the rate limiter as long as it takes (actors restarting, a
                # held run): math.inf, not None, which would mean the client's short default and
                # end the run after reconnect_timeout_s of normal waiting.
                # reopen=False: a stream the iterator reopened by itself could reach a restarted
                # replay unseen, its rate limiter never set to what this learner has taken.
                # expect_server_id: a replay restarted between that Info and this Sample answers
                # ABORTED, and the stream meets it before taking anything from it.
                self._iterator = client.sample(self.batch_size, prefetch=self.prefetch, timeout=math.inf,
                                               reopen=False, expect_server_id=self._server_id or "")
                for batch in self._iterator:
                    down_since = None
                    self.received += 1
                    pending.append(batch)
                    if len(pending) == self.group:
                        group, pending = jax.device_put(pending), []
                        if not self._put(group):
                            return
                if self._stop.is_set():
                    return
                raise RuntimeError("replay ended the sample stream")
            except (grpc.RpcError, RuntimeError, OSError) as err:
                if self._stop.is_set():
                    return
                code = err.code() if isinstance(err, grpc.RpcError) else None
                if code is not None and not grpc_common.is_retryable(err) and code not in (
                        grpc.StatusCode.CANCELLED, grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.ABORTED):
                    self._put(err)
                    return
                if code == grpc.StatusCode.DEADLINE_EXCEEDED and "rate limiter" in (err.details() or ""):
                    # Waiting for data is normal (actors compiling or restarting), never "unreachable".
                    down_since = None
                else:
                    down_since = down_since or time.monotonic()
                if down_since is not None and time.monotonic() - down_since > self._reconnect_timeout:
                    self._put(RuntimeError(f"replay unreachable for {self._reconnect_timeout:.0f}s: {err}"))
                    return
                self.reconnects += 1
                self.log.warning("sample stream failed (%s); reconnecting", code.name if code else err)
                time.sleep(0.5)
            finally:
                if self._iterator is not None:
                    self._iterator.close()
                    self._iterator = None

    def _meet(self, client: ReplayClient) -> None:
        server_id = client.info().server_id
        if self._server_id is not None and server_id != self._server_id and self._on_new_server is not None:
            taken = (self._applied_before + self.received) * self.batch_size
            change = self._on_new_server(taken)
            if change:
                self.log.info("a restarted replay: its rate limiter set to the %d sequences this learner has "
                              "taken (%+d)", taken, change)
        self._server_id = server_id

    def close(self) -> None:
        self._stop.set()
        it = self._iterator
        if it is not None:
            it.close()
        self._thread.join(timeout=10)


class LearnerLoop(Worker):
    def __init__(self, cfg: C.Config, *, replay_resolve, token: str | None, host: str, port: int,
                 checkpoint_dir: str, run_dir: str | None = None, on_address=None, all_claimed=None,
                 metrics=None, on_restore=None):
        self.log = role_logger(run_dir, "learner")
        super().__init__("learner", self.log)
        self.cfg, self.sc = cfg, RC.parse(cfg)
        self._replay_resolve, self._token = replay_resolve, token
        self.host, self._port, self.checkpoint_dir = host, port, checkpoint_dir
        self._on_address = on_address
        # all_claimed() -> bool: every env step of the run is taken by an actor.
        self._all_claimed = all_claimed
        # on_restore(sequences the restored state has sampled): replay's rate limiter counts
        # what was drawn; batches drawn and never applied would be lost to the run's budget.
        self._on_restore = on_restore
        self.state = "starting"
        self.core: LearnerCore | None = None
        self.server: ParameterServer | None = None
        self.restored_from: str | None = None
        self.target = RC.target_grad_steps(cfg)
        self.env_steps = 0
        self.done = False
        self.wait_s = 0.0
        self.busy_s = 0.0
        self.last_checkpoint: str | None = None
        self.last_checkpoint_steps: int | None = None
        self.fence: Fence | None = None
        self._metrics: list = []
        self._progress: list = []  # (unix time, grad_steps) after each group: for policy lag
        self._metrics_lock = threading.Lock()
        self._stream: BatchStream | None = None
        self._info: ReplayClient | None = None
        self.address: str | None = None
        self.metrics = metrics

    # -- loop ----------------------------------------------------------------------
    def main(self) -> None:
        cfg, sc = self.cfg, self.sc
        self.state = "compiling"
        core = LearnerCore(cfg)
        # Taken before the restore: from here on a predecessor still alive behind a
        # partition (its host declared lost, this learner started elsewhere) can neither
        # checkpoint nor prune ours, and fails on its next checkpoint.
        self.fence = Fence(self.checkpoint_dir, "learner")
        self.fence.take()
        path = core.restore(self.checkpoint_dir)
        if path is not None:
            self.restored_from = str(path)
            self.log.info("restored %s at %d gradient steps", path, core.grad_steps)
        if self.metrics is not None:
            # A restarted learner's counter carries on from its checkpoint: the run's count.
            self.metrics.inc_updates(core.grad_steps)
        if self._on_restore is not None:
            change = self._on_restore(core.grad_steps * cfg.train.batch_size)
            if change:
                self.log.info("replay's rate limiter aligned to %d updates (%+d sequences)", core.grad_steps, change)
        self.core = core
        serving = dict(token=self._token, workers=RC.params_workers(sc), **RC.server_tls(sc))
        self.server = ParameterServer(self.host, self._port, **serving)
        try:
            self.server.start()
        except (RuntimeError, OSError):  # the previous port is taken: any free one, found again through the registry
            self.server = ParameterServer(self.host, 0, **serving)
            self.server.start()
        self.address = self.server.address
        self._publish()
        if self._on_address is not None:
            self._on_address(self.address)
        self.log.info("parameters served on %s (epoch %d)", self.address, self.server.epoch)
        self._info = ReplayClient(self._replay_resolve(), token=self._token, timeout=sc.connect_timeout_s,
                                  **RC.client_tls(sc))
        self._refresh_env_steps()
        publish_every = RC.publish_every(cfg, sc)
        last_publish, last_ckpt = core.grad_steps, time.monotonic()
        self.state = "waiting for data"
        self._stream = BatchStream(self._replay_resolve, self._token, cfg.train.batch_size, core.group,
                                   sc.prefetch, 1, sc.reconnect_timeout_s, sc.connect_timeout_s, self.log,
                                   tls=RC.client_tls(sc), applied_before=core.grad_steps,
                                   on_new_server=self._on_restore)
        first = True
        last_batch = time.monotonic()
        starved, waited = False, 0.0
        watchdog = self.stall_watchdog(cfg.train.watchdog_s, self.metrics).start()
        try:
            while not self.stopping.is_set() and core.grad_steps < self.target:
                watchdog.beat(f"{self.state} at {core.grad_steps} gradient steps")
                started = time.perf_counter()
                batches = self._stream.get(timeout=0.5)
                waited += time.perf_counter() - started
                if batches is None:
                    if self._starved(time.monotonic() - last_batch):
                        starved = True  # the wait for batches that never come is no data wait
                        break
                    continue
                if not first:  # before the first update the wait is for min_size and compiles
                    self.wait_s += waited
                    if self.metrics is not None:
                        self.metrics.inc_data_wait(waited)
                waited = 0.0
                last_batch = time.monotonic()
                self.state = "learning"
                started = time.perf_counter()
                steps_before = core.grad_steps
                metrics = core.step(batches)
                jax.block_until_ready(metrics)
                if not first:  # the first call compiles
                    self.busy_s += time.perf_counter() - started
                first = False
                with self._metrics_lock:
                    self._metrics.append(metrics)
                    self._progress.append((time.time(), core.grad_steps))
                if self.metrics is not None:
                    self.metrics.inc_updates(core.grad_steps - steps_before)
                    self.metrics.set_sample_age(core.sample_age_mean)
                if core.grad_steps - last_publish >= publish_every:
                    self._refresh_env_steps()
                    self._publish()
                    last_publish = core.grad_steps
                if time.monotonic() - last_ckpt >= sc.learner_checkpoint_interval_s:
                    self.checkpoint()
                    last_ckpt = time.monotonic()
            if core.grad_steps >= self.target or starved:
                self._refresh_env_steps()
                self._publish()
                self.server.set_progress(finished=True)
                self.done = True
                self.state = "done"
                self.log.info("finished at %d gradient steps (target %d%s)", core.grad_steps, self.target,
                              "; replay holds the run's last sequences and admits no more samples" if starved else "")
            watchdog.stop()
            self._stream.close()
            self.checkpoint()
            # Keep serving the final parameters (evaluator, late actors) until stopped.
            self.stopping.wait()
        except FencedError as err:
            self.log.error("stopping: %s", err)  # the replacement learner owns the run's state now
            raise
        except BaseException:
            # The state between two updates is consistent: keep it for --resume.
            if self.core is not None and self.last_checkpoint_steps != self.core.grad_steps:
                self.checkpoint()
            raise
        finally:
            watchdog.stop()
            if self._stream is not None:
                self._stream.close()
            self.server.stop()
            self._info.close()
            self.state = "stopped"

    def _starved(self, idle_s: float) -> bool:
        """All of the run's env steps are taken, replay holds them, and its rate limiter
        admits no more samples. (Batches drawn and never applied before a stop or crash are
        given back to the limiter when the restored learner starts: `on_restore`.)

        Claimed is not enough: a lost actor's claims are given back by its next incarnation
        and run again, seconds later, and a learner that ended on "all claimed" would miss
        their updates. Only if replay never gets there (a claim counted twice when the
        registry restarted) does it end short, after reconnect_timeout_s of idling."""
        if idle_s < STARVED_AFTER_S:
            return False
        if self._all_claimed is not None and not self._all_claimed():
            return False
        self._refresh_env_steps()
        if self.env_steps >= RC.total_inserts(self.cfg) * self.cfg.train.num_steps:
            return True
        if self._all_claimed is not None and idle_s > self.sc.reconnect_timeout_s:
            self.log.warning("every env step is claimed but replay holds %d of the run's %d sequences after %.0f s "
                             "idle: ending short", self.env_steps // self.cfg.train.num_steps,
                             RC.total_inserts(self.cfg), idle_s)
            return True
        return False

    def _refresh_env_steps(self) -> None:
        try:
            self.env_steps = int(self._info.info(timeout=2.0).inserts) * self.cfg.train.num_steps
        except grpc.RpcError as err:  # replay restarting: keep the last known count
            self.log.info("replay info: %s", err.code().name)

    def _publish(self) -> None:
        core = self.core
        spec = core.env_spec
        self.server.publish(core.agent_params(), core.grad_steps, num_agents=spec.num_agents,
                            shared=self.cfg.network.share_agent_params, env_steps=self.env_steps,
                            grad_steps=core.grad_steps)
        if self.metrics is not None:
            self.metrics.set_param_version(core.grad_steps)
            self.metrics.inc_params_published()

    def checkpoint(self) -> str:
        path = self.core.save(self.checkpoint_dir, self.sc.keep_checkpoints, self.fence)
        self.last_checkpoint, self.last_checkpoint_steps = str(path), self.core.grad_steps
        self.log.info("checkpoint %s", path)
        return self.last_checkpoint

    # -- driver side ---------------------------------------------------------------
    def drain(self) -> dict:
        """Per-update metrics since the last drain, as numpy arrays [U, ...]."""
        with self._metrics_lock:
            groups, self._metrics = self._metrics, []
            progress, self._progress = self._progress, []
        if not groups:
            return {}
        host = jax.device_get(groups)
        out = {k: np.concatenate([np.asarray(g[k]) for g in host]) for k in host[0]}
        out["_progress"] = np.asarray(progress, dtype=np.float64)
        return out

    def status(self) -> dict:
        core = self.core
        counters = dict(core.counters) if core is not None else {}
        return {
            "state": self.state, "error": self.error, "finished": self.finished, "done": self.done,
            "grad_steps": counters.get("grad_steps", 0), "target": self.target, "env_steps": self.env_steps,
            "wait_s": self.wait_s, "busy_s": self.busy_s,
            "staleness_mean": core.sample_age_mean if core is not None else None,
            "staleness_max": counters.get("staleness_max"), "restored_from": self.restored_from,
            "restored": core.restored if core is not None else None,
            "restores": counters.get("restores", 0), "address": self.address,
            "last_checkpoint": self.last_checkpoint, "pid": os.getpid(),
            "stream_reconnects": self._stream.reconnects if self._stream else 0,
        }
