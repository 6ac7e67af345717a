"""Cluster mode: the same run on a running Ray cluster, launched by `ray job submit`.

    ray job submit --working-dir . -- decadqn train --mode cluster --config ... \\
        --set run.run_dir=/shared/runs

The roles are placed through placement groups, a bundle per role (services.placement: one
PACK group by default, so a small cluster keeps gRPC traffic on one node when it can;
learner and replay can get a STRICT_PACK group of their own, actors can SPREAD, and custom
node resources pin either side to chosen nodes). They bind the address of the node they
land on, and they find each other through the run's registry actor (named Ray
actors), never through hard-coded addresses. The run directory must be reachable by the
roles that write it (learner and replay checkpoints, logs): a shared filesystem, or the
head node for a single-node cluster.
"""
from __future__ import annotations

import os
import socket
import warnings

from decadqn_core import config as C
from decadqn_core.curves import RunDir
from services import run_config as RC
from services.launch.driver import DistributedRun, Placement, write_run_file
from services.launch.preflight import PreflightError
from services.launch.run_local import namespace_for

PLACEMENT_TIMEOUT_S = 120.0


def groups(cfg: C.Config) -> list[tuple[str, list[tuple[str, dict]]]]:
    """The run's placement groups: (strategy, [(role, bundle)]), per services.placement."""
    sc = RC.parse(cfg)
    pl = sc.placement

    def bundle(cpus: float, resource: str) -> dict:
        # A bundle cannot be empty: a role that reserves no CPU still gets a token share.
        return {"CPU": max(cpus, 0.01), **({resource: 0.01} if resource else {})}

    services = [("learner", bundle(sc.cpus.learner, pl.services_resource))]
    if not sc.replay_address:
        services.append(("replay", bundle(sc.cpus.replay, pl.services_resource)))
    workers = [(f"actor{i}", bundle(sc.cpus.actor, pl.actors_resource)) for i in range(sc.num_actors)]
    if cfg.train.test_interval > 0:
        workers.append(("evaluator", bundle(sc.cpus.evaluator, pl.actors_resource)))
    if pl.learner_with_replay:
        return [("STRICT_PACK", services), (pl.strategy, workers)]
    return [(pl.strategy, services + workers)]


def probe_cluster(address: str | None = None, timeout: float = 30.0) -> str:
    """The cluster's GCS address, checked to answer and to accept this client's Ray token,
    in seconds: ray.init itself retries an unreachable or token-refusing cluster for
    minutes before it gives up. A live GCS answers at once; the 30 s limit is for a loaded
    head, which must not be reported as unreachable."""
    import grpc
    from ray._private.services import canonicalize_bootstrap_address
    from ray._raylet import AuthenticationTokenLoader

    address = address or os.environ.get("RAY_ADDRESS") or "auto"
    try:
        gcs = canonicalize_bootstrap_address(address)
    except (ValueError, ConnectionError) as err:
        gcs, reason = None, str(err)
    else:
        reason = "none found"
    if gcs is None:
        raise PreflightError(f"cluster mode: no Ray cluster at {address!r} ({reason}); start one with `ray start "
                             f"--head` and submit with `ray job submit`, or set RAY_ADDRESS")
    host, _, port = gcs.rpartition(":")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as err:
        raise PreflightError(f"cluster mode: the Ray cluster at {gcs} is unreachable ({err})") from None
    loader = AuthenticationTokenLoader.instance()
    metadata = tuple(loader.get_token_for_http_header().items()) if loader.has_token() else ()
    from ray.core.generated import gcs_service_pb2, gcs_service_pb2_grpc

    with ray_channel(gcs) as channel:
        stub = gcs_service_pb2_grpc.NodeInfoGcsServiceStub(channel)
        try:
            stub.GetClusterId(gcs_service_pb2.GetClusterIdRequest(), timeout=timeout, metadata=metadata)
        except grpc.RpcError as err:
            if err.code() == grpc.StatusCode.UNAUTHENTICATED:
                where = ("no token found" if not metadata
                         else "the token from RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token")
                raise PreflightError(f"cluster mode: the Ray cluster at {gcs} rejected {where} "
                                     f"(token authentication is on by default in Ray 2.60)") from None
            raise PreflightError(f"cluster mode: the Ray cluster at {gcs} did not answer: {err.code().name}") from None
    return gcs


def ray_channel(address: str):
    """A channel to a Ray server as Ray's own processes open it: TLS when RAY_USE_TLS is on
    (with RAY_TLS_SERVER_CERT / RAY_TLS_SERVER_KEY / RAY_TLS_CA_CERT), so the probe works
    on a cluster with TLS on instead of failing its handshake."""
    import grpc

    if os.environ.get("RAY_USE_TLS", "0").lower() not in ("1", "true"):
        return grpc.insecure_channel(address)
    from ray._common.tls_utils import load_certs_from_env

    try:
        chain, key, ca = load_certs_from_env()
    except (RuntimeError, OSError) as err:
        raise PreflightError(f"cluster mode: RAY_USE_TLS is on but its certificates cannot be loaded: {err}") from None
    return grpc.secure_channel(address, grpc.ssl_channel_credentials(root_certificates=ca, private_key=key,
                                                                      certificate_chain=chain))


def service_hosts(sc: RC.ServicesConfig) -> list[str]:
    """The addresses the run's services will bind: services.host, or every live node's."""
    import ray

    if sc.host:
        return [sc.host]
    return [n["NodeManagerAddress"] for n in ray.nodes() if n.get("Alive")]


def connect() -> None:
    """Join the running cluster (inside `ray job submit`, RAY_ADDRESS points at it). Named
    actors are always looked up with the run's namespace, so none is set here."""
    import ray

    gcs = probe_cluster()
    try:
        ray.init(address=gcs, log_to_driver=False, configure_logging=False)
    except ConnectionError as err:
        raise PreflightError(f"cluster mode: cannot join the Ray cluster at {gcs}: {err}") from None


def run(cfg: C.Config, run: RunDir, progress: bool | None = None, hold_at_env_steps: int | None = None) -> dict:
    import ray
    from ray.util.placement_group import placement_group, remove_placement_group

    write_run_file(run, "cluster")
    warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
    namespace = namespace_for(run)
    if not ray.is_initialized():
        connect()
    pgs = []
    try:
        index = {}
        for g, (strategy, roles) in enumerate(groups(cfg)):
            pg = placement_group([b for _, b in roles], strategy=strategy, name=f"{namespace}-roles-{g}")
            pgs.append(pg)
            index.update({role: (pg, i) for i, (role, _) in enumerate(roles)})
            ready, _ = ray.wait([pg.ready()], timeout=PLACEMENT_TIMEOUT_S)
            if not ready:
                need = sum(b["CPU"] for _, b in roles)
                raise PreflightError(
                    f"cluster mode: the cluster cannot place {', '.join(r for r, _ in roles)} ({strategy}, "
                    f"{need:g} CPUs{_extra(roles)}; it has {ray.cluster_resources().get('CPU', 0):g} CPUs on "
                    f"{len([n for n in ray.nodes() if n.get('Alive')])} nodes); lower services.num_actors or "
                    f"services.cpus.*, or check services.placement")
        return DistributedRun(cfg, run, mode="cluster", namespace=namespace, placement=Placement(index),
                              progress=progress, hold_at_env_steps=hold_at_env_steps).train()
    finally:
        for pg in pgs:
            remove_placement_group(pg)
        ray.shutdown()


def _extra(roles) -> str:
    names = sorted({k for _, b in roles for k in b if k != "CPU"})
    return f" and resource {', '.join(names)}" if names else ""
