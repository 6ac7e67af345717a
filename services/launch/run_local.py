"""Local mode: the whole distributed system on this machine.

Ray is started here with `ray.init(num_cpus=...)` (local_mode is deprecated), every gRPC
service listens on 127.0.0.1, and each role reserves a fraction of a CPU so that learner,
actors, evaluator and replay fit on a 2-core machine.
"""
from __future__ import annotations

import logging
import os
import warnings

from decadqn_core import config as C
from decadqn_core.curves import RunDir
from services import run_config as RC
from services.launch.driver import DistributedRun, write_run_file

log = logging.getLogger("decadqn.driver")


def preflight(cfg: C.Config) -> None:
    """Before Ray starts or a run directory exists: a replay service the run was pointed at
    must answer, accept the token and hold sequences of this config's shape."""
    sc = RC.parse(cfg)
    from services.launch.preflight import check_exposure

    check_exposure(sc, [sc.host or "127.0.0.1"])
    if not sc.replay_address:
        return
    from decadqn_core.envs import make_env
    from decadqn_core.update import build, critic_hidden_size
    from services.launch.preflight import check_replay
    from services.roles.specs import table_spec
    from services.rpc import grpc_common

    env = make_env(cfg.env)
    spec = table_spec(cfg, env.spec, critic_hidden_size(build(cfg, env.spec)))
    try:
        token = grpc_common.load_token(sc.token_file) if sc.token_file else None
    except (OSError, ValueError) as err:
        raise C.ConfigError(f"services.token_file: {err}") from None
    source = f"the token in services.token_file={sc.token_file}" if sc.token_file else "no token"
    check_replay(sc.replay_address, token, spec, sc.connect_timeout_s, source, tls=RC.client_tls(sc))


def namespace_for(run: RunDir) -> str:
    return f"decadqn-{run.path.name}"


# Ray gives a new node's raylet a fixed 30 s to register with the GCS; on a loaded machine it
# can take longer and ray.init raises (seen on a 2-core machine running the test suite), the
# same failure the netns tool retries for `ray start`.
NODE_START_TRIES = 3
NODE_START_TIMEOUT = "timed out during startup"


def init_local_ray(tries: int = NODE_START_TRIES, address: str | None = "local", **kwargs) -> None:
    """ray.init(address=address, **kwargs), started again (at most `tries` times in all) when
    the node it starts did not register in Ray's time; each failed try's processes are
    stopped first. Any other error is raised at once. (address None: a sweep's, which joins
    a `ray start` cluster of this machine if there is one, else starts a node.)"""
    import ray

    if os.environ.get("RAY_AUTH_MODE", "").strip().lower() == "disabled":
        log.warning("RAY_AUTH_MODE=disabled: the Ray instance this run starts listens beyond loopback (Ray 2.60 "
                    "binds its GCS, raylet and agents to every interface or the machine's address, whatever the "
                    "node address) and answers anyone who reaches this machine; leave Ray's token "
                    "authentication on (docs/distributed.md, Security)")
    for attempt in range(1, tries + 1):
        before = _ray_children()
        try:
            ray.init(address=address, **kwargs)
            return
        except Exception as err:
            if NODE_START_TIMEOUT not in str(err) or attempt == tries:
                raise
            log.warning("ray.init: the node did not register within Ray's 30 s (try %d of %d); starting it again",
                        attempt, tries)
            ray.shutdown()
            _stop(_ray_children() - before)


def _ray_children() -> set:
    """This process's descendants that are Ray's (GCS, raylet, its Python daemons)."""
    import psutil

    found = set()
    for child in psutil.Process().children(recursive=True):
        try:
            cmd = " ".join(child.cmdline())
        except psutil.Error:
            continue
        if "gcs_server" in cmd or "raylet" in cmd or f"{os.sep}ray{os.sep}" in cmd:
            found.add(child)
    return found


def _stop(processes: set, grace_s: float = 10.0) -> None:
    import psutil

    for p in processes:
        try:
            p.terminate()
        except psutil.Error:
            pass
    _, alive = psutil.wait_procs(list(processes), timeout=grace_s)
    for p in alive:
        try:
            p.kill()
        except psutil.Error:
            pass


def run(cfg: C.Config, run: RunDir, progress: bool | None = None, hold_at_env_steps: int | None = None) -> dict:
    import ray

    sc = RC.parse(cfg)
    write_run_file(run, "local")
    # Ray starts its processes by fork+exec from this (JAX-importing) process; exec follows
    # at once, so JAX's warning about forking a threaded process does not apply.
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
    # address="local": a Ray of this run's own, even when a `ray start` cluster runs on this
    # machine (ray.init() without an address would join that one and refuse num_cpus).
    init_local_ray(num_cpus=sc.num_cpus or os.cpu_count(), namespace=namespace_for(run), include_dashboard=False,
                   log_to_driver=False, object_store_memory=256 << 20, configure_logging=False)
    try:
        return DistributedRun(cfg, run, mode="local", namespace=namespace_for(run), progress=progress,
                              hold_at_env_steps=hold_at_env_steps).train()
    finally:
        ray.shutdown()
