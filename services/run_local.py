"""Local mode: the whole distributed system on this machine.

Ray is started here with `ray.init(num_cpus=...)` (local_mode is deprecated), every gRPC
service listens on 127.0.0.1, and each role reserves a fraction of a CPU so that learner,
actors, evaluator and replay fit on a 2-core machine.
"""
from __future__ import annotations

import os
import warnings

from decadqn_core import config as C
from decadqn_core.curves import RunDir
from services import run_config as RC
from services.launch import DistributedRun, run_token, write_run_file


def preflight(cfg: C.Config, run: RunDir) -> None:
    """Before Ray starts: a replay service the run was pointed at must answer, accept our
    token and hold sequences of this config's shape."""
    sc = RC.parse(cfg)
    if not sc.replay_address:
        return
    from decadqn_core.envs import make_env
    from decadqn_core.update import build, critic_hidden_size
    from services.preflight import check_replay
    from services.specs import table_spec

    env = make_env(cfg.env)
    spec = table_spec(cfg, env.spec, critic_hidden_size(build(cfg, env.spec)))
    source = f"the token in services.token_file={sc.token_file}" if sc.token_file else "the run's own token"
    check_replay(sc.replay_address, run_token(run, sc), spec, sc.connect_timeout_s, source)


def namespace_for(run: RunDir) -> str:
    return f"decadqn-{run.path.name}"


def run(cfg: C.Config, run: RunDir, progress: bool | None = None) -> dict:
    import ray

    sc = RC.parse(cfg)
    preflight(cfg, run)
    write_run_file(run, "local")
    # Ray starts its processes by fork+exec from this (JAX-importing) process; exec follows
    # at once, so JAX's warning about forking a threaded process does not apply.
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
    ray.init(num_cpus=sc.num_cpus or os.cpu_count(), namespace=namespace_for(run), include_dashboard=False,
             log_to_driver=False, object_store_memory=256 << 20, configure_logging=False)
    try:
        return DistributedRun(cfg, run, mode="local", namespace=namespace_for(run), progress=progress).train()
    finally:
        ray.shutdown()
