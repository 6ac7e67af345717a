"""The roles as Ray actors, and the options they are started with.

Each Ray actor is a thin shell: its constructor starts the role's loop on a thread and
returns, so the actor keeps answering poll/stop calls while it works, and a restart by Ray
(after a crash) runs the constructor again, which resumes the role: the learner from its
latest checkpoint, the replay from its own, an actor with fresh environments.
"""
from __future__ import annotations

import logging
import os
import time

import ray

from decadqn_core import config as C
from services import run_config as RC
from services.roles.role_base import jax_env
from services.rpc.addresses import REGISTRY_NAME, Registry, node_address, previous_port, registry, resolver


def node_host(mode: str, sc: RC.ServicesConfig) -> str:
    if sc.host:
        return sc.host
    return "127.0.0.1" if mode == "local" else ray.util.get_node_ip_address()


class LoopRole:
    """A learner, actor or evaluator loop inside a Ray actor."""

    def __init__(self, kind: str, cfg: C.Config, *, namespace: str, mode: str, token: str, run_dir: str,
                 index: int = 0, next_test: int = 0):
        sc = RC.parse(cfg)
        reg = registry(namespace)
        name = f"{kind}{index}" if kind == "actor" else kind
        incarnation = ray.get(reg.started.remote(name))
        replay = resolver(namespace, "replay", sc.reconnect_timeout_s)
        params = resolver(namespace, "params", sc.reconnect_timeout_s)
        from services.observe import metrics as M

        # Every role exports what it is the source of (ROLE_METRICS), on its own port.
        self.metrics = M.serve_run_metrics(cfg, os.path.basename(run_dir.rstrip("/")), kind, index)
        if kind == "learner":
            from services.roles.learner import LearnerLoop

            host = node_host(mode, sc)
            total = RC.total_inserts(cfg)
            self.loop = LearnerLoop(cfg, replay_resolve=replay, token=token, host=host,
                                    port=previous_port(namespace, "params", host),
                                    checkpoint_dir=os.path.join(run_dir, "checkpoints", "learner"), run_dir=run_dir,
                                    on_address=lambda address: ask_registry(lambda: reg.set.remote("params", address),
                                                                    sc.reconnect_timeout_s),
                                    all_claimed=lambda: ask_registry(reg.claimed.remote,
                                                                     sc.reconnect_timeout_s) >= total,
                                    metrics=self.metrics, on_restore=lambda n: _align_replay(namespace, n))
        elif kind == "actor":
            from services.roles.actor import ActorLoop

            total = RC.total_inserts(cfg)
            self.loop = ActorLoop(cfg, index, replay_resolve=replay, params_resolve=params, token=token,
                                  incarnation=incarnation, run_dir=run_dir,
                                  claim=lambda n: ask_registry(lambda: reg.claim.remote(n, total, name, incarnation),
                                                       sc.reconnect_timeout_s),
                                  give_back=lambda stored: ask_registry(lambda: reg.give_back.remote(name, stored),
                                                                sc.reconnect_timeout_s),
                                  writer_prefix=ask_registry(lambda: reg.writer_prefix.remote(name),
                                                             sc.reconnect_timeout_s),
                                  metrics=self.metrics)
        elif kind == "evaluator":
            from services.roles.evaluator import EvaluatorLoop

            self.loop = EvaluatorLoop(cfg, params_resolve=params, token=token, next_test=next_test, run_dir=run_dir,
                                      metrics=self.metrics)
        else:
            raise ValueError(f"unknown role {kind!r}")
        self.incarnation = incarnation
        self.loop.log.info("%s start %d on node %s", name, incarnation, node_address())
        self.loop.start()

    def poll(self) -> dict:
        """Status plus what accumulated since the last poll (curve material)."""
        return {"status": {**self.loop.status(), "incarnation": self.incarnation, "node": node_address()},
                "data": self.loop.drain()}

    def call(self, method: str, *args):
        return getattr(self.loop, method)(*args)

    def stop(self, timeout: float = 60.0) -> dict:
        self.loop.stopping.set()
        self.loop.join(timeout)
        if self.metrics is not None:
            self.metrics.close_later()
        return {"status": self.loop.status(), "data": self.loop.drain()}


class ReplayRole:
    def __init__(self, cfg: C.Config, spec_dicts: list, *, namespace: str, mode: str, token: str, run_dir: str):
        from services.replay.spec import TableSpec
        from services.roles.replay_host import ReplayHost

        sc = RC.parse(cfg)
        reg = registry(namespace)
        self.incarnation = ray.get(reg.started.remote("replay"))
        host = node_host(mode, sc)
        self.host = ReplayHost(cfg, TableSpec.from_dicts(spec_dicts), host=host,
                               port=previous_port(namespace, "replay", host), token=token,
                               checkpoint_dir=os.path.join(run_dir, "checkpoints", "replay"), run_dir=run_dir,
                               metrics_name=os.path.basename(run_dir.rstrip("/")))
        self.host.log.info("replay start %d on node %s", self.incarnation, node_address())
        ray.get(reg.init_claims.remote(self.host.info()["inserts"]))
        ray.get(reg.set.remote("replay", self.host.address))

    def poll(self) -> dict:
        return {"status": {**self.host.info(), "incarnation": self.incarnation, "error": None, "node": node_address()},
                "data": None}

    def checkpoint(self) -> str | None:
        return self.host.checkpoint()

    def align_samples(self, consumed: int) -> int:
        return self.host.align_samples(consumed)

    def stop(self, timeout: float = 60.0) -> dict:
        self.host.stop()
        return {"status": self.host.info(writers=True), "data": None}


def ask_registry(call, timeout: float):
    """ray.get(call()) on the registry, asked again while Ray restarts it (its node lost):
    it comes back with its state (Registry's state file). A claim whose answer was lost
    may count twice; the run then ends one rollout short rather than failing."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return ray.get(call(), timeout=timeout)
        except ray.exceptions.RayActorError:
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)


def _align_replay(namespace: str, consumed: int) -> int | None:
    """Tell the run's replay role how many sequences the (restored) learner has used; None
    when the replay is not a role of this run (services.replay_address)."""
    try:
        replay = ray.get_actor("replay", namespace=namespace)
    except ValueError:
        return None
    try:
        return ray.get(replay.align_samples.remote(consumed), timeout=60)
    except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError) as err:
        # Replay restarting: the learner goes on; at worst the run ends a few updates short.
        logging.getLogger("decadqn.learner").warning("could not align replay's rate limiter: %s", err)
        return None


def role_env(sc: RC.ServicesConfig, threads: int | None = None) -> dict:
    from services.observe import metrics as M

    env = jax_env(threads or sc.jax_threads, sc.compile_cache)
    env.update(niceness_env(sc.role_niceness))
    # An operator's metrics overrides (discovery directory, bind host) reach every role.
    env.update({k: v for k, v in os.environ.items() if k in M.ENV_VARS})
    return {"env_vars": env}


def niceness_env(niceness: int) -> dict[str, str]:
    """A Ray worker renices itself by RAY_worker_niceness from its environment (default 15)
    when it starts; in a role's runtime_env it sets that role's."""
    return {"RAY_worker_niceness": str(niceness)}


def start_registry(namespace: str, options: dict | None = None, state_path: str | None = None,
                   niceness: int = 0):
    """The run's registry, on the driver's node unless options place it: with num_cpus=0,
    Ray's default puts it on any host, and losing that host would stall every role's
    claims and lookups while Ray restarts it. Hard affinity: the driver's node going ends
    the run anyway, and a soft one was not kept (Ray 2.60, a 3-host cluster: 0-CPU actors
    with soft affinity to the driver's node landed there 3 times in 9)."""
    options = dict(options or {})
    if "scheduling_strategy" not in options:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        options["scheduling_strategy"] = NodeAffinitySchedulingStrategy(
            node_id=ray.get_runtime_context().get_node_id(), soft=False)
    options.setdefault("runtime_env", {"env_vars": niceness_env(niceness)})
    return ray.remote(Registry).options(name=REGISTRY_NAME, namespace=namespace, num_cpus=0, max_restarts=-1,
                                        **options).remote(state_path)


def start_loop_role(kind: str, cfg: C.Config, *, namespace: str, mode: str, token: str, run_dir: str,
                    num_cpus: float, max_restarts: int, options: dict | None = None, **kwargs):
    sc = RC.parse(cfg)
    name = f"{kind}{kwargs.get('index', 0)}" if kind == "actor" else kind
    return ray.remote(LoopRole).options(
        name=name, namespace=namespace, num_cpus=num_cpus, max_restarts=max_restarts, max_concurrency=4,
        runtime_env=role_env(sc), **(options or {}),
    ).remote(kind, cfg, namespace=namespace, mode=mode, token=token, run_dir=run_dir, **kwargs)


def start_replay_role(cfg: C.Config, spec_dicts: list, *, namespace: str, mode: str, token: str, run_dir: str,
                      num_cpus: float, max_restarts: int, options: dict | None = None):
    return ray.remote(ReplayRole).options(
        name="replay", namespace=namespace, num_cpus=num_cpus, max_restarts=max_restarts, max_concurrency=4,
        runtime_env={"env_vars": role_env(RC.parse(cfg))["env_vars"]}, **(options or {}),
    ).remote(cfg, spec_dicts, namespace=namespace, mode=mode, token=token, run_dir=run_dir)
