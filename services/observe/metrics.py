"""Run-level Prometheus metrics: definitions, exporter and file-based service discovery.

Every process of a run that exports metrics (the fused trainer, the distributed driver,
learner, actors, evaluator) builds a `RunMetrics` in a registry of its own, serves it on
127.0.0.1 (port 0 picks a free one) and drops a target file into a discovery directory,
which Prometheus' `file_sd_configs` (deploy/prometheus/prometheus.yml) watches. Nothing
has to know ports in advance, and a run that ends removes its file. What each process
exports is ROLE_METRICS[role]: one owner per counter, so dashboards sum a run's parts.

Naming: `decadqn_` prefix, base units (seconds, ratios in [0, 1]), `_total` on counters.
The only labels are run / algorithm / environment / seed, so one run is a handful of
series. Per-agent values (L_Q, projection residual) are exported as the mean over agents
plus the max over agents (the worst agent is what one watches for); the per-agent numbers
stay in the run's curves.jsonl. An `agent` label would be bounded too, but the agreed
label set is the four above and dashboards stay simpler without it.
"""
from __future__ import annotations

import atexit
import dataclasses
import json
import logging
import math
import os
from pathlib import Path
import re
import socket
import threading
from typing import Any, Iterable, Mapping

from prometheus_client import CollectorRegistry, Counter, Gauge, start_http_server

from decadqn_files.atomic import pid_alive, write_atomic
from decadqn_files.private import shared_dir

log = logging.getLogger(__name__)

LABELS = ("run", "algorithm", "environment", "seed")
PREFIX = "decadqn_"

SD_DIR_ENV = "DECADQN_PROM_SD_DIR"
PORT_ENV = "DECADQN_METRICS_PORT"
HOST_ENV = "DECADQN_METRICS_HOST"
ADVERTISE_ENV = "DECADQN_METRICS_ADVERTISE_HOST"
ENABLED_ENV = "DECADQN_METRICS"
ENV_VARS = (SD_DIR_ENV, PORT_ENV, HOST_ENV, ADVERTISE_ENV, ENABLED_ENV)
# One well-known place per machine, as Ray's own discovery file, so that the shipped scrape
# config finds runs started from any directory (a Ray job runs in a copy of the repo).
DEFAULT_SD_DIR = "/tmp/decadqn/prometheus_sd"


@dataclasses.dataclass(frozen=True)
class MetricDef:
    """One run-level metric. `name` is the exported name (counters end in _total)."""
    name: str
    kind: str  # "gauge" | "counter"
    help: str


# The one list of run-level metrics; dashboards and docs are checked against it.
RUN_METRICS: tuple[MetricDef, ...] = (
    # learning curves
    MetricDef("decadqn_env_steps_total", "counter", "Environment steps taken (all envs, all actors)."),
    MetricDef("decadqn_episodes_total", "counter", "Training episodes finished."),
    MetricDef("decadqn_learner_updates_total", "counter", "Gradient steps of the learner."),
    MetricDef("decadqn_train_return", "gauge",
              "Mean episodic return (the sparse task reward) of the training episodes of the last log interval."),
    MetricDef("decadqn_train_shaped_return", "gauge",
              "Mean episodic shaped return of the training episodes of the last log interval (OvercookedV2)."),
    MetricDef("decadqn_train_win_rate", "gauge",
              "Fraction of the training episodes of the last log interval that were won (SMAX), 0 to 1."),
    MetricDef("decadqn_test_return", "gauge", "Mean episodic return of the latest greedy decentralized test."),
    MetricDef("decadqn_test_shaped_return", "gauge", "Mean shaped return of the latest greedy test."),
    MetricDef("decadqn_test_win_rate", "gauge", "Win rate of the latest greedy test (SMAX), 0 to 1."),
    MetricDef("decadqn_test_env_steps", "gauge", "Environment steps at which the latest greedy test ran."),
    MetricDef("decadqn_epsilon", "gauge", "Exploration epsilon of the acting policy."),
    MetricDef("decadqn_env_steps_per_second", "gauge", "Environment steps per second over the last log interval."),
    # losses and diagnostics (means over the updates of the last log interval)
    MetricDef("decadqn_loss", "gauge", "Total loss the update minimizes."),
    MetricDef("decadqn_loss_u", "gauge",
              "Loss L_U of the centralized critic U (Dec-ADQN); the baselines' TD loss on the team value "
              "(IQL: the mean of the agents' TD losses)."),
    MetricDef("decadqn_loss_q", "gauge", "Loss L_Q of the decentralized agents, mean over agents."),
    MetricDef("decadqn_loss_q_max", "gauge", "Loss L_Q of the decentralized agents, max over agents."),
    MetricDef("decadqn_projection_residual", "gauge",
              "Mean squared residual (y - Q_i)^2 of the agents' Q values against the target y, mean over "
              "agents (at the projection: the conditional variance of y given agent i's information)."),
    MetricDef("decadqn_projection_residual_max", "gauge", "Projection residual of the agents, max over agents."),
    MetricDef("decadqn_q_mean", "gauge", "Mean Q value of the taken actions."),
    MetricDef("decadqn_target_mean", "gauge", "Mean TD target y."),
    MetricDef("decadqn_grad_norm", "gauge", "Global gradient norm before clipping."),
    # parameters
    MetricDef("decadqn_param_version", "gauge",
              "Version of the agents' parameters this process holds (learner: published; actor: acting with)."),
    MetricDef("decadqn_param_staleness_versions", "gauge",
              "How many versions the parameters that acted lag the learner's latest (0 in fused mode)."),
    MetricDef("decadqn_params_published_total", "counter", "Parameter versions published by the learner."),
    # learner (distributed mode)
    MetricDef("decadqn_learner_data_wait_seconds_total", "counter",
              "Seconds the learner waited for sampled batches after its first update: replay's rate limiter "
              "holding it back, or actors too slow."),
    MetricDef("decadqn_learner_sample_age_updates", "gauge",
              "Mean age, in learner updates, of the parameters that generated the sequences sampled so far."),
    # run lifecycle
    MetricDef("decadqn_run_start_time_seconds", "gauge", "Unix time at which this process started the run."),
    MetricDef("decadqn_progress_time_seconds", "gauge",
              "Unix time of this process's last progress (a chunk, an update, a rollout, a legitimate wait): "
              "alert on time() minus it above the watchdog's limit."),
    MetricDef("decadqn_stalled", "gauge",
              "1 when this process's stall watchdog fired (no progress for train.watchdog_s); it then exits."),
)

# curve-row key -> gauge (the same value, one for one)
_ROW_GAUGES = {
    "train_return": "decadqn_train_return",
    "train_shaped_return": "decadqn_train_shaped_return",
    "train_win_rate": "decadqn_train_win_rate",
    "test_return": "decadqn_test_return",
    "test_shaped_return": "decadqn_test_shaped_return",
    "test_win_rate": "decadqn_test_win_rate",
    "eps": "decadqn_epsilon",
    "env_steps_per_s": "decadqn_env_steps_per_second",
    "loss": "decadqn_loss",
    "loss_u": "decadqn_loss_u",
    "q_mean": "decadqn_q_mean",
    "target_mean": "decadqn_target_mean",
    "grad_norm": "decadqn_grad_norm",
}
# per-agent list in the row -> (mean gauge, max gauge)
_ROW_PER_AGENT = {
    "loss_q": ("decadqn_loss_q", "decadqn_loss_q_max"),
    "residual": ("decadqn_projection_residual", "decadqn_projection_residual_max"),
}

# What each process exports. A counter has exactly one owner per run (or, for actors, is a
# part that dashboards sum), so `sum by (run, ...)` counts every step once in every mode.
# The distributed driver relays the curve rows as gauges (the same value twice, e.g. a test
# return from it and from the evaluator, is harmless under `max by (run, ...)`), so the last
# values stay scrapable while it lingers after the roles have stopped.
ROLE_METRICS: dict[str, frozenset[str] | None] = {
    "fused": None,  # everything: one process is the whole run
    "driver": frozenset({*_ROW_GAUGES.values(), *(n for pair in _ROW_PER_AGENT.values() for n in pair),
                         "decadqn_test_env_steps", "decadqn_param_staleness_versions",
                         "decadqn_run_start_time_seconds"}),
    "learner": frozenset({"decadqn_progress_time_seconds", "decadqn_stalled",
                          "decadqn_learner_updates_total", "decadqn_params_published_total", "decadqn_param_version",
                          "decadqn_learner_data_wait_seconds_total", "decadqn_learner_sample_age_updates",
                          "decadqn_run_start_time_seconds"}),
    "actor": frozenset({"decadqn_progress_time_seconds", "decadqn_stalled",
                        "decadqn_env_steps_total", "decadqn_episodes_total", "decadqn_param_version",
                        "decadqn_epsilon", "decadqn_run_start_time_seconds"}),
    "evaluator": frozenset({"decadqn_test_return", "decadqn_test_shaped_return", "decadqn_test_win_rate",
                            "decadqn_test_env_steps", "decadqn_param_version", "decadqn_run_start_time_seconds"}),
}


def metric_names() -> set[str]:
    """Every metric name of RUN_METRICS (counters with their _total)."""
    return {m.name for m in RUN_METRICS}


def registry_sample_names(registry: CollectorRegistry) -> set[str]:
    """The sample names of every family in a registry, children or not: what a dashboard
    may query (a labelled metric with no child yet exports nothing, but will)."""
    names = set()
    for family in registry.collect():
        if family.type == "counter":
            names |= {family.name + "_total", family.name + "_created"}
        elif family.type == "histogram":
            names |= {family.name + s for s in ("_bucket", "_sum", "_count", "_created")}
        elif family.type == "summary":
            names |= {family.name + s for s in ("_sum", "_count", "_created")}
        else:
            names.add(family.name)
    return names


@dataclasses.dataclass(frozen=True)
class RunLabels:
    run: str
    algorithm: str
    environment: str
    seed: str

    def as_dict(self) -> dict[str, str]:
        return dataclasses.asdict(self)


def labels_for(cfg, run_name: str) -> RunLabels:
    """The four labels of a run from its config; `run_name` is usually the run directory's name."""
    from decadqn_core.curves import env_label

    return RunLabels(run=run_name, algorithm=cfg.algo.name, environment=env_label(cfg), seed=str(cfg.train.seed))


class RunMetrics:
    """The run-level metrics of one process, all with the same four label values.

    Counters are created at zero when the object is made (so rate() has a start); gauges
    appear on their first value, so a dashboard never shows a test return that did not
    happen. Methods for the distributed roles: observe_row, inc_env_steps, inc_episodes,
    inc_updates, set_param_version, set_staleness, inc_params_published.
    """

    def __init__(self, labels: RunLabels | Mapping[str, str], registry: CollectorRegistry | None = None,
                 role: str = "fused"):
        if role not in ROLE_METRICS:
            raise ValueError(f"unknown metrics role {role!r}; one of {sorted(ROLE_METRICS)}")
        owned = ROLE_METRICS[role]
        if not isinstance(labels, RunLabels):
            labels = RunLabels(**{k: str(labels[k]) for k in LABELS})
        self.labels = labels
        self.registry = registry or CollectorRegistry()
        self._lock = threading.Lock()
        self._metrics: dict[str, Any] = {}
        values = [getattr(labels, k) for k in LABELS]
        for m in RUN_METRICS:
            if owned is not None and m.name not in owned:
                continue
            if m.kind == "counter":
                # prometheus_client appends _total itself.
                metric = Counter(m.name[: -len("_total")], m.help, LABELS, registry=self.registry)
                self._metrics[m.name] = metric.labels(*values)
            else:
                metric = Gauge(m.name, m.help, LABELS, registry=self.registry)
                self._metrics[m.name] = _LazyChild(metric, values)
        # Curve rows carry cumulative counts; counters move by the difference.
        self._last = {"env_steps": 0, "grad_steps": 0}

    def _gauge(self, name: str, value) -> None:
        if value is None or name not in self._metrics:
            return
        value = float(value)
        if math.isfinite(value):
            self._metrics[name].set(value)

    def observe_row(self, row: Mapping[str, Any]) -> None:
        """Export one curve row (train or test), as FusedTrainer.train(on_row=...) passes them."""
        with self._lock:
            if row.get("kind") == "test":
                for key in ("test_return", "test_shaped_return", "test_win_rate"):
                    self._gauge(_ROW_GAUGES[key], row.get(key))
                self._gauge("decadqn_test_env_steps", row.get("env_steps"))
            else:
                for key, name in _ROW_GAUGES.items():
                    if not key.startswith("test_"):
                        self._gauge(name, row.get(key))
                for key, (mean_name, max_name) in _ROW_PER_AGENT.items():
                    per_agent = [float(v) for v in (row.get(key) or []) if v is not None]
                    if per_agent:
                        self._gauge(mean_name, sum(per_agent) / len(per_agent))
                        self._gauge(max_name, max(per_agent))
                if row.get("episodes"):
                    self._inc("decadqn_episodes_total", float(row["episodes"]))
            self._advance("env_steps", row.get("env_steps"), "decadqn_env_steps_total")
            self._advance("grad_steps", row.get("grad_steps"), "decadqn_learner_updates_total")

    def _advance(self, key: str, value, counter: str) -> None:
        if value is None:
            return
        delta = int(value) - self._last[key]
        if delta > 0:
            self._inc(counter, delta)
            self._last[key] = int(value)

    def _inc(self, name: str, n: float) -> None:
        if n > 0 and name in self._metrics:
            self._metrics[name].inc(n)

    # -- for the distributed roles, which count as they go rather than per curve row ----------
    def inc_env_steps(self, n: int) -> None:
        with self._lock:
            self._inc("decadqn_env_steps_total", n)
            self._last["env_steps"] += n

    def inc_episodes(self, n: float) -> None:
        self._inc("decadqn_episodes_total", n)

    def inc_updates(self, n: int = 1) -> None:
        with self._lock:
            self._inc("decadqn_learner_updates_total", n)
            self._last["grad_steps"] += n

    def set_param_version(self, version: int) -> None:
        self._gauge("decadqn_param_version", version)

    def set_staleness(self, versions: float) -> None:
        self._gauge("decadqn_param_staleness_versions", versions)

    def inc_params_published(self, n: int = 1) -> None:
        self._inc("decadqn_params_published_total", n)

    def inc_data_wait(self, seconds: float) -> None:
        self._inc("decadqn_learner_data_wait_seconds_total", seconds)

    def set_sample_age(self, updates: float | None) -> None:
        self._gauge("decadqn_learner_sample_age_updates", updates)

    def set_epsilon(self, eps: float) -> None:
        self._gauge("decadqn_epsilon", eps)

    def set_start_time(self, unix_s: float) -> None:
        self._gauge("decadqn_run_start_time_seconds", unix_s)

    def set_progress_time(self, unix_s: float) -> None:
        self._gauge("decadqn_progress_time_seconds", unix_s)

    def set_stalled(self) -> None:
        self._gauge("decadqn_stalled", 1)


class _LazyChild:
    """A gauge child that is created on its first set, so no 0 is exported before a value."""

    def __init__(self, metric: Gauge, values: list[str]):
        self._metric, self._values, self._child = metric, values, None

    def set(self, value: float) -> None:
        if self._child is None:
            self._child = self._metric.labels(*self._values)
        self._child.set(value)


# -- exporter -------------------------------------------------------------------------------
class Exporter:
    """/metrics of one registry over HTTP on host:port (port 0: a free one)."""

    def __init__(self, registry: CollectorRegistry, host: str = "127.0.0.1", port: int = 0):
        self._server, self._thread = start_http_server(port, addr=host, registry=registry)
        self.host = host
        self.port = self._server.server_address[1]

    @property
    def address(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None


# -- file-based service discovery -----------------------------------------------------------
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


class TargetFile:
    """One Prometheus file_sd target file: `[{"targets": [...], "labels": {...}}]`.

    Written atomically (a temporary name outside the *.json glob, then a rename) so that
    Prometheus never reads half a file. The name carries host and pid, so files left by a
    killed process on this host can be recognized and pruned.
    """

    def __init__(self, sd_dir: str | Path, target: str, labels: Mapping[str, str], role: str):
        self.sd_dir = shared_dir(sd_dir)  # several users' runs may announce themselves here
        prune_stale(self.sd_dir)
        port = target.rsplit(":", 1)[-1]
        host = _UNSAFE.sub("_", socket.gethostname())
        run = _UNSAFE.sub("_", str(labels.get("run", "run")))[:80]
        self.path = self.sd_dir / f"{run}.{role}.{host}.{os.getpid()}.{port}.json"
        body = [{"targets": [target], "labels": {k: str(v) for k, v in labels.items()}}]
        write_atomic(self.path, json.dumps(body, indent=1))

    def remove(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


def prune_stale(sd_dir: str | Path) -> list[Path]:
    """Remove target files of processes on this host that no longer exist."""
    host = _UNSAFE.sub("_", socket.gethostname())
    removed = []
    for path in Path(sd_dir).glob("*.json"):
        parts = path.name.split(".")
        # run.role.host.pid.port.json
        if len(parts) < 6 or parts[-4] != host or not parts[-3].isdigit():
            continue
        if not pid_alive(int(parts[-3])):
            try:
                path.unlink()
                removed.append(path)
            except (FileNotFoundError, PermissionError):  # PermissionError: another user's, in a sticky dir
                pass
    return removed


def advertised_host(host: str) -> str:
    """The address Prometheus should scrape for an exporter bound to `host`:
    $DECADQN_METRICS_ADVERTISE_HOST if set (on Kubernetes, the pod IP), else the bind
    address, else (a wildcard bind) this host's address as its name resolves."""
    if os.environ.get(ADVERTISE_ENV):
        return os.environ[ADVERTISE_ENV]
    if host not in ("0.0.0.0", "::", ""):
        return host
    try:
        return socket.gethostbyname(socket.gethostname())
    except OSError:
        return socket.gethostname()


def register_target(sd_dir: str | Path, host: str, port: int, labels: RunLabels | Mapping[str, str],
                    role: str) -> TargetFile:
    """Announce an exporter that is already listening (e.g. a replay server's --metrics-port)
    to Prometheus with the run's labels; call .remove() when it stops."""
    if isinstance(labels, RunLabels):
        labels = labels.as_dict()
    scrape_host = advertised_host(host)
    target = f"[{scrape_host}]:{port}" if ":" in scrape_host else f"{scrape_host}:{port}"
    return TargetFile(sd_dir, target, labels, role)


# -- configuration ----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class MetricsConfig:
    """`services.metrics` of a run config; the DECADQN_METRICS* / DECADQN_PROM_SD_DIR
    environment variables override it (an operator points a whole sweep elsewhere)."""
    enabled: bool = True
    host: str = "127.0.0.1"
    # 0: a free port, announced through the discovery directory. `port` is the fused
    # trainer's or the distributed driver's; actor i listens on actor_port + i.
    port: int = 0
    learner_port: int = 0
    actor_port: int = 0
    evaluator_port: int = 0
    replay_port: int = 0
    # Directory of file_sd target files; "" means DEFAULT_SD_DIR.
    sd_dir: str = ""
    # Keep /metrics up this long after the run ends, so the final values are scraped.
    linger_s: float = 0.0


def parse_config(cfg) -> MetricsConfig:
    from decadqn_core import config as C

    services = cfg.services if isinstance(cfg.services, dict) else {}
    raw = services.get("metrics") or {}
    if not isinstance(raw, dict):
        raise C.ConfigError(f"services.metrics: expected a mapping, got {type(raw).__name__}")
    mc = C.build_typed(MetricsConfig, dict(raw), "services.metrics")
    env = os.environ
    if ENABLED_ENV in env:
        value = env[ENABLED_ENV].strip().lower()
        if value not in ("0", "1", "true", "false", "on", "off"):
            raise C.ConfigError(f"{ENABLED_ENV}: expected 0 or 1, got {env[ENABLED_ENV]!r}")
        mc = dataclasses.replace(mc, enabled=value in ("1", "true", "on"))
    if env.get(HOST_ENV):
        mc = dataclasses.replace(mc, host=env[HOST_ENV])
    if env.get(PORT_ENV):
        if not env[PORT_ENV].isdigit():
            raise C.ConfigError(f"{PORT_ENV}: expected a port number, got {env[PORT_ENV]!r}")
        mc = dataclasses.replace(mc, port=int(env[PORT_ENV]))
    if env.get(SD_DIR_ENV):
        mc = dataclasses.replace(mc, sd_dir=env[SD_DIR_ENV])
    if not mc.sd_dir:
        mc = dataclasses.replace(mc, sd_dir=DEFAULT_SD_DIR)
    for key in ("port", "learner_port", "actor_port", "evaluator_port", "replay_port"):
        if not 0 <= getattr(mc, key) < 65536:
            raise C.ConfigError(f"services.metrics.{key}: must be in [0, 65535], got {getattr(mc, key)}")
    if mc.linger_s < 0:
        raise C.ConfigError(f"services.metrics.linger_s: must be >= 0, got {mc.linger_s}")
    return mc


class ServedRegistry:
    """A registry's /metrics endpoint plus its discovery file, for one process of one run.

    Use as a context manager, or call close() / close_later(); an atexit hook removes the
    discovery file of a process that exits without closing.
    """

    def __init__(self, registry: CollectorRegistry, labels: RunLabels, mc: MetricsConfig, name: str, port: int = 0):
        self.config = mc
        try:
            self.exporter = Exporter(registry, mc.host, port)
        except OSError as err:
            if port == 0:
                raise
            # A fixed port taken (another run on this machine): metrics on a free one, still
            # found through the discovery file, rather than a role that cannot start.
            log.warning("metrics port %d of %s: %s; serving on a free port", port, name, err)
            self.exporter = Exporter(registry, mc.host, 0)
        self.target = register_target(mc.sd_dir, mc.host, self.exporter.port, labels, name)
        atexit.register(self.target.remove)
        self._closed = False
        # Set to end the linger early: the driver's Ctrl-C or SIGTERM after the run has stopped.
        self.linger_ended = threading.Event()

    @property
    def port(self) -> int:
        return self.exporter.port

    def close(self, linger: bool = True) -> None:
        if self._closed:
            return
        self._closed = True
        if linger and self.config.linger_s > 0:
            self.linger_ended.wait(self.config.linger_s)
        self.target.remove()
        atexit.unregister(self.target.remove)
        self.exporter.stop()

    def close_later(self) -> None:
        """Close after linger_s on a daemon thread: a role's stop call returns at once and its
        final values stay scrapable while the process lives (the driver lingers too)."""
        if self.config.linger_s > 0:
            threading.Thread(target=self.close, name="metrics-linger", daemon=True).start()
        else:
            self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ServedMetrics(ServedRegistry):
    """RunMetrics of one role, served (see ServedRegistry)."""

    def __init__(self, labels: RunLabels, mc: MetricsConfig, role: str, index: int = 0):
        import time

        self.metrics = RunMetrics(labels, role=role)
        self.metrics.set_start_time(time.time())
        name = f"{role}{index}" if role == "actor" else role
        super().__init__(self.metrics.registry, labels, mc, name, port_for(mc, role, index))

    def __getattr__(self, name):
        # observe_row, set_param_version, ... go straight to the RunMetrics.
        if name == "metrics":
            raise AttributeError(name)
        return getattr(self.metrics, name)


def port_for(mc: MetricsConfig, role: str, index: int = 0) -> int:
    """The configured port of a role's exporter (0: a free one)."""
    if role == "actor":
        return mc.actor_port + index if mc.actor_port else 0
    return {"learner": mc.learner_port, "evaluator": mc.evaluator_port, "replay": mc.replay_port}.get(role, mc.port)


def serve_run_metrics(cfg, run_name: str, role: str, index: int = 0) -> ServedMetrics | None:
    """Start exporting the run-level metrics this process owns (ROLE_METRICS[role]), per
    `services.metrics`; None when metrics are disabled."""
    mc = parse_config(cfg)
    if not mc.enabled:
        return None
    return ServedMetrics(labels_for(cfg, run_name), mc, role, index)


def serve_registry(cfg, run_name: str, registry: CollectorRegistry, role: str) -> ServedRegistry | None:
    """Serve another registry of a run (the replay service's) with the run's labels on its
    discovery file; None when metrics are disabled."""
    mc = parse_config(cfg)
    if not mc.enabled:
        return None
    return ServedRegistry(registry, labels_for(cfg, run_name), mc, role, port_for(mc, role))


def read_targets(sd_dir: str | Path) -> list[dict]:
    """Every target group in a discovery directory (what Prometheus would read)."""
    groups = []
    for path in sorted(Path(sd_dir).glob("*.json")):
        try:
            groups.extend(json.loads(path.read_text()))
        except (OSError, json.JSONDecodeError):
            continue  # a file removed or replaced while reading; Prometheus skips it too
    return groups


def all_exported_names(extra: Iterable[CollectorRegistry] = ()) -> set[str]:
    """Sample names of the run metrics and the replay service: what dashboards may use."""
    from services.replay.metrics import ReplayMetrics

    names = registry_sample_names(RunMetrics(RunLabels("-", "-", "-", "-")).registry)
    names |= registry_sample_names(ReplayMetrics().registry)
    for r in extra:
        names |= registry_sample_names(r)
    return names
