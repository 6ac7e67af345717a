"""Cluster mode: the same run on a running Ray cluster, launched by `ray job submit`.

    ray job submit --working-dir . -- decadqn train --mode cluster --config ... \\
        --set run.run_dir=/shared/runs

The roles are placed through one placement group (a bundle per role; PACK by default, so
a small cluster keeps gRPC traffic on one node when it can), they bind the address of the
node they land on, and they find each other through the run's registry actor (named Ray
actors), never through hard-coded addresses. The run directory must be reachable by the
roles that write it (learner and replay checkpoints, logs): a shared filesystem, or the
head node for a single-node cluster.
"""
from __future__ import annotations

import os
import warnings

from decadqn_core import config as C
from decadqn_core.curves import RunDir
from services import run_config as RC
from services.launch import DistributedRun, Placement, write_run_file
from services.preflight import PreflightError
from services.run_local import namespace_for, preflight

PLACEMENT_TIMEOUT_S = 120.0


def bundles(cfg: C.Config) -> tuple[list[dict], dict[str, int]]:
    sc = RC.parse(cfg)
    roles = [("learner", sc.cpus.learner)]
    if not sc.replay_address:
        roles.append(("replay", sc.cpus.replay))
    roles += [(f"actor{i}", sc.cpus.actor) for i in range(sc.num_actors)]
    if cfg.train.test_interval > 0:
        roles.append(("evaluator", sc.cpus.evaluator))
    # A bundle cannot be empty: a role that reserves no CPU still gets a token share.
    return [{"CPU": max(cpus, 0.01)} for _, cpus in roles], {name: i for i, (name, _) in enumerate(roles)}


def connect(namespace: str) -> None:
    import ray

    address = os.environ.get("RAY_ADDRESS", "auto")
    try:
        ray.init(address=address, namespace=namespace, log_to_driver=False, configure_logging=False)
    except ConnectionError as err:
        raise PreflightError(f"cluster mode: no Ray cluster at {address!r} ({err}); start one with `ray start "
                             f"--head` or submit with `ray job submit`") from None


def run(cfg: C.Config, run: RunDir, progress: bool | None = None) -> dict:
    import ray
    from ray.util.placement_group import placement_group, remove_placement_group

    preflight(cfg, run)
    write_run_file(run, "cluster")
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
    namespace = namespace_for(run)
    connect(namespace)
    pg = None
    try:
        specs, index = bundles(cfg)
        pg = placement_group(specs, strategy="PACK", name=f"{namespace}-roles")
        ready, _ = ray.wait([pg.ready()], timeout=PLACEMENT_TIMEOUT_S)
        if not ready:
            need = sum(b["CPU"] for b in specs)
            raise PreflightError(f"cluster mode: the cluster cannot place the run's roles ({len(specs)} bundles, "
                                 f"{need:g} CPUs; it has {ray.cluster_resources().get('CPU', 0):g}); lower "
                                 f"services.num_actors or services.cpus.*")
        return DistributedRun(cfg, run, mode="cluster", namespace=namespace, placement=Placement(pg, index),
                              progress=progress).train()
    finally:
        if pg is not None:
            remove_placement_group(pg)
        ray.shutdown()
