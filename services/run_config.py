"""The `services:` section of a run config, validated into a typed object.

The core keeps `Config.services` a free-form mapping so that it does not depend on the
services; this module gives it the same strictness as the rest of the config (unknown keys,
wrong types and impossible values fail with the dotted key), and derives the numbers the
distributed run needs from `train:` so that it keeps the fused trainer's ratios.
"""
from __future__ import annotations

import dataclasses
import math
import os
from typing import Optional

from decadqn_core import config as C
from decadqn_core.budget import num_updates
from decadqn_core.config import Config, ConfigError


@dataclasses.dataclass(frozen=True)
class RoleCpus:
    """Ray CPU reservations; fractional so that every role fits on a 2-core machine."""
    learner: float = 0.7
    actor: float = 0.3
    replay: float = 0.2
    evaluator: float = 0.2


PLACEMENT_STRATEGIES = ("PACK", "SPREAD", "STRICT_SPREAD")


@dataclasses.dataclass(frozen=True)
class PlacementConfig:
    """Where cluster mode puts the roles (Ray placement groups; see docs/distributed.md)."""
    # Strategy of the actors' and evaluator's group (and of every role's when learner and
    # replay are not grouped): PACK fills a node before the next, so a small cluster keeps
    # gRPC traffic local; SPREAD puts each on another node when it can (a lost node then
    # takes fewer of them); STRICT_SPREAD insists, and fails to place with too few nodes.
    strategy: str = "PACK"
    # Learner and replay on one node (their own STRICT_PACK group): the sample stream, the
    # run's heaviest link, stays inside it.
    learner_with_replay: bool = False
    # Custom Ray resources (`ray start --resources='{"name": 1}'`) that the learner's and
    # replay's bundles, or the actors' and evaluator's, require: they land only on nodes
    # offering them (a GPU node for the learner, cheap nodes for actors). "": any node.
    services_resource: str = ""
    actors_resource: str = ""


@dataclasses.dataclass(frozen=True)
class ServicesConfig:
    num_actors: int = 2
    # Env steps each actor runs between parameter pulls; 0: every rollout.
    param_sync: int = 0
    # Samples per inserted sequence; None keeps the fused ratio num_epochs * batch_size / num_envs.
    samples_per_insert: Optional[float] = None
    # Allowed drift of the rate limiter, in rollouts of one actor (num_envs sequences) worth of
    # samples; must be >= 1 so the learner can make the last updates of the run.
    error_buffer_rollouts: float = 4.0
    # Batches the learner's sample stream decodes ahead (plus one group on device). Drawn
    # batches count for replay's rate limiter, so the ones in flight when the learner stops
    # are lost to it: keep this small.
    prefetch: int = 2
    # Publish parameters every this many updates; 0: every num_epochs (once per rollout's worth).
    publish_interval: int = 0
    learner_checkpoint_interval_s: float = 60.0
    replay_checkpoint_interval_s: float = 60.0
    # What each actor keeps of its acknowledged inserts until replay's next checkpoint holds
    # them (bytes), to resend them to a replay restarted from that checkpoint; an actor
    # that reaches it waits for the checkpoint. 0: keep nothing (a replay crash then loses
    # what it stored since its last checkpoint). See docs/replay.md.
    replay_resend_bytes: int = 256 << 20
    keep_checkpoints: int = 2
    # Address services bind; None: 127.0.0.1 in local mode, the node's address in cluster mode.
    host: Optional[str] = None
    # File holding the bearer token of replay and parameter service; None: a fresh random one
    # per run, kept in the run directory.
    token_file: Optional[str] = None
    # host:port of a replay service that is already running (else the run starts its own).
    replay_address: Optional[str] = None
    # TLS of every link of the run (replay and parameter service, all their clients): the
    # servers' certificate chain and key (PEM; in cluster mode the same paths on every node,
    # with the nodes' addresses among the certificate's names: hostnames are verified), and
    # the CA the clients verify it with. All three, or none.
    tls_cert: Optional[str] = None
    tls_key: Optional[str] = None
    tls_ca: Optional[str] = None
    # The name clients check the certificate for, instead of the address they dial.
    tls_server_name: Optional[str] = None
    # Services reachable beyond loopback (cluster mode, or a non-loopback services.host)
    # refuse to start without TLS: the token and every trajectory would cross the network
    # in clear. true says that is intended (a trusted network).
    plaintext: bool = False
    # Local mode: CPUs Ray may use (0: all of this machine's).
    num_cpus: float = 0
    cpus: RoleCpus = RoleCpus()
    placement: PlacementConfig = PlacementConfig()
    # How long a role waits for a service to answer at start before the run fails.
    connect_timeout_s: float = 15.0
    # How long roles keep reconnecting to a service that went away before giving up.
    reconnect_timeout_s: float = 180.0
    # Threads each role's XLA may use; roles share the machine.
    jax_threads: int = 1
    # Niceness the roles (and the registry) add to their node's: 0 runs them at the
    # priority the run was started with (`nice decadqn train` still works). Ray's default
    # for workers is 15, at which any busy process beside a local run takes the CPU from
    # every role (docs/distributed.md); 15 restores it.
    role_niceness: int = 0
    # JAX persistent compilation cache shared by the roles and runs: "user" is this user's
    # private $XDG_CACHE_HOME/decadqn/jax (0700; the system temp directory is shared by every
    # user), "" disables, any other path is used as given.
    compile_cache: str = "user"
    # Seconds between polls of the roles by the driver (progress bar, curve rows).
    poll_interval_s: float = 1.0
    # Ray actor restarts per role after a crash (-1: unlimited; a lost node's roles restart too).
    max_restarts: int = -1
    # The run fails, with the role's last error, when a role restarts more than
    # restart_limit times within restart_window_s (a crash loop); -1: never.
    restart_limit: int = 5
    restart_window_s: float = 600.0
    # Prometheus exporter settings of every role; parsed and checked by services.metrics.
    metrics: dict = dataclasses.field(default_factory=dict)


def parse(cfg: Config) -> ServicesConfig:
    if not isinstance(cfg.services, dict):
        raise ConfigError(f"services: expected a mapping, got {type(cfg.services).__name__}")
    # The core's own typed walker, so `services.*` errors read like every other key's.
    return validate(C.build_typed(ServicesConfig, dict(cfg.services), "services"), cfg)


def validate(sc: ServicesConfig, cfg: Config) -> ServicesConfig:
    t = cfg.train
    if sc.num_actors < 1:
        raise ConfigError(f"services.num_actors: must be >= 1, got {sc.num_actors}")
    for key in ("param_sync", "publish_interval", "num_cpus", "replay_resend_bytes"):
        if getattr(sc, key) < 0:
            raise ConfigError(f"services.{key}: must be >= 0, got {getattr(sc, key)}")
    if sc.prefetch < 1:
        raise ConfigError(f"services.prefetch: must be >= 1, got {sc.prefetch}")
    if sc.keep_checkpoints < 1:
        raise ConfigError(f"services.keep_checkpoints: must be >= 1, got {sc.keep_checkpoints}")
    if sc.jax_threads < 1:
        raise ConfigError(f"services.jax_threads: must be >= 1, got {sc.jax_threads}")
    if not 0 <= sc.role_niceness <= 19:
        raise ConfigError(f"services.role_niceness: must be in 0..19 (an increment; lowering it needs root), "
                          f"got {sc.role_niceness}")
    if sc.samples_per_insert is not None and not sc.samples_per_insert > 0:
        raise ConfigError(f"services.samples_per_insert: must be > 0, got {sc.samples_per_insert}")
    if sc.error_buffer_rollouts < 1:
        raise ConfigError(
            f"services.error_buffer_rollouts: must be >= 1 (the learner's last updates need one rollout of "
            f"slack), got {sc.error_buffer_rollouts}")
    if sc.placement.strategy not in PLACEMENT_STRATEGIES:
        raise ConfigError(f"services.placement.strategy: one of {', '.join(PLACEMENT_STRATEGIES)}, "
                          f"got {sc.placement.strategy!r}")
    if sc.restart_limit < -1:
        raise ConfigError(f"services.restart_limit: must be >= -1 (-1: no limit), got {sc.restart_limit}")
    for key in ("connect_timeout_s", "reconnect_timeout_s", "poll_interval_s", "restart_window_s"):
        if not getattr(sc, key) > 0:
            raise ConfigError(f"services.{key}: must be > 0, got {getattr(sc, key)}")
    for role in ("learner", "actor", "replay", "evaluator"):
        if getattr(sc.cpus, role) < 0:
            raise ConfigError(f"services.cpus.{role}: must be >= 0, got {getattr(sc.cpus, role)}")
    tls = {k: getattr(sc, k) for k in ("tls_cert", "tls_key", "tls_ca")}
    if any(tls.values()) and not all(tls.values()):
        missing = sorted(k for k, v in tls.items() if not v)
        raise ConfigError(f"services.{missing[0]}: TLS needs tls_cert, tls_key and tls_ca together "
                          f"(missing: {', '.join('services.' + m for m in missing)})")
    for key, path in tls.items():
        if path and not os.path.isfile(path):
            raise ConfigError(f"services.{key}: no such file {path!r}")
    if sc.plaintext and sc.tls_cert:
        raise ConfigError("services.plaintext: true together with services.tls_cert: choose one")
    if sc.replay_address is not None and ":" not in sc.replay_address:
        raise ConfigError(f"services.replay_address: expected host:port, got {sc.replay_address!r}")
    from services.observe import metrics as M

    M.parse_config(cfg)
    if min_size(cfg) > t.buffer_size:
        raise ConfigError(
            f"train.buffer_size: {t.buffer_size} sequences cannot hold the {min_size(cfg)} that learning_starts="
            f"{t.learning_starts} and batch_size={t.batch_size} need before the first update")
    return sc


# -- server sizes ----------------------------------------------------------------------------
# Each open stream holds one of a gRPC server's threads for its whole life. Beyond the
# streams the run keeps open, room for unary calls (Info of learner, driver, actors at
# connect; preflight) and for a reconnecting client's old stream that the server has not
# yet seen close.
RPC_MARGIN = 16


def replay_workers(sc: ServicesConfig) -> int:
    """Threads (= concurrent calls) of the run's replay server: one insert stream per
    actor (two while it reconnects), the learner's sample stream, and the margin."""
    return 2 * sc.num_actors + 1 + RPC_MARGIN


def params_workers(sc: ServicesConfig) -> int:
    """Threads of the parameter service: every actor's and the evaluator's pull at once."""
    return sc.num_actors + 1 + RPC_MARGIN


# -- TLS -----------------------------------------------------------------------------------
def server_tls(sc: ServicesConfig) -> dict:
    """Keyword arguments of ReplayServer/ParameterServer configs for the run's TLS (or its
    explicit plaintext on a trusted network)."""
    return {"tls_cert": sc.tls_cert, "tls_key": sc.tls_key} if sc.tls_cert else {"plaintext": sc.plaintext}


def client_tls(sc: ServicesConfig) -> dict:
    """Keyword arguments of every client (ReplayClient, ParameterClient, open_channel)."""
    if not sc.tls_ca:
        return {}
    return {"root_cert": sc.tls_ca, **({"server_name": sc.tls_server_name} if sc.tls_server_name else {})}


# -- numbers derived from train: (the fused trainer's schedule) -----------------------------
def samples_per_insert(cfg: Config, sc: ServicesConfig) -> float:
    t = cfg.train
    return sc.samples_per_insert or t.num_epochs * t.batch_size / t.num_envs


def error_buffer(cfg: Config, sc: ServicesConfig) -> float:
    spi = samples_per_insert(cfg, sc)
    one_rollout = spi * cfg.train.num_envs
    # The replay limiter also needs error_buffer >= max(1, spi) and a band wider than one sample.
    return max(sc.error_buffer_rollouts * one_rollout, cfg.train.batch_size, 1.0, spi)


def first_learning_iteration(cfg: Config) -> int:
    """The fused trainer's first iteration (1-based) that runs updates."""
    t = cfg.train
    by_steps = math.ceil(t.learning_starts / (t.num_envs * t.num_steps))
    by_batch = math.ceil(t.batch_size / t.num_envs)
    return max(1, by_steps, by_batch)


def min_size(cfg: Config) -> int:
    """Sequences stored before the learner samples: where the fused trainer starts learning."""
    return first_learning_iteration(cfg) * cfg.train.num_envs


def target_grad_steps(cfg: Config) -> int:
    """Gradient steps the fused trainer makes over the whole run; the learner stops there."""
    return max(0, num_updates(cfg) - first_learning_iteration(cfg) + 1) * cfg.train.num_epochs


def total_inserts(cfg: Config) -> int:
    """Sequences the actors insert over the run (num_steps env steps each)."""
    return num_updates(cfg) * cfg.train.num_envs


def param_sync_steps(cfg: Config, sc: ServicesConfig) -> int:
    return sc.param_sync or cfg.train.num_envs * cfg.train.num_steps


def publish_every(cfg: Config, sc: ServicesConfig) -> int:
    return sc.publish_interval or cfg.train.num_epochs
