"""Checks that fail a run before anything trains, each with a message that says which:
an unreachable replay address, a token it rejects, a table of another shape."""
from __future__ import annotations

import grpc

from services.proto_gen.decadqn.v1 import replay_pb2, replay_pb2_grpc
from services.replay.spec import TableSpec
from services.rpc import grpc_common


class PreflightError(RuntimeError):
    pass


def check_exposure(sc, hosts) -> None:
    """Refuse services reachable beyond loopback without TLS, unless services.plaintext
    says so: the run's token and every trajectory would cross the network in clear."""
    exposed = sorted({h for h in hosts if h and not grpc_common.is_loopback(h)})
    if exposed and not sc.tls_cert and not sc.plaintext:
        raise PreflightError(
            f"the run's services would listen on {', '.join(exposed)} (not loopback) without TLS: set "
            f"services.tls_cert, services.tls_key and services.tls_ca, or services.plaintext=true on a trusted "
            f"network")
    # Every address a role connects to, too: a replay elsewhere gets the token and every
    # trajectory over the network.
    remote = sc.replay_address and grpc_common.split_host_port(sc.replay_address)[0]
    if remote and not grpc_common.is_loopback(remote) and not sc.tls_ca and not sc.plaintext:
        raise PreflightError(
            f"services.replay_address: {sc.replay_address} is not a loopback address and the run has no TLS: "
            "set services.tls_ca (the replay's CA; and tls_cert/tls_key for the run's own services), or "
            "services.plaintext=true on a trusted network")


def check_replay(address: str, token: str | None, spec: TableSpec | None, timeout: float,
                 token_source: str = "the run's token", tls: dict | None = None) -> replay_pb2.TableInfo:
    """One connection attempt and one Info call, no retries: a run pointed at the wrong
    place should say so in seconds, not after minutes of backoff."""
    channel = grpc_common.open_channel(address, token=token, **(tls or {}))
    try:
        try:
            grpc.channel_ready_future(channel).result(timeout=timeout)
        except grpc.FutureTimeoutError:
            raise PreflightError(f"services.replay_address: replay service at {address} is unreachable "
                                 f"(no connection within {timeout:g}s"
                                 f"{'; with TLS: does its certificate verify with services.tls_ca?' if tls else ''})"
                                 ) from None
        stub = replay_pb2_grpc.ReplayServiceStub(channel)
        try:
            info = stub.Info(replay_pb2.InfoRequest(), timeout=timeout)
        except grpc.RpcError as err:
            if err.code() == grpc.StatusCode.UNAUTHENTICATED:
                raise PreflightError(f"replay service at {address} rejected {token_source} "
                                     f"(UNAUTHENTICATED): set services.token_file to the server's token file") from None
            raise PreflightError(f"replay service at {address}: {err.code().name}: {err.details()}") from None
        if not info.tables:
            raise PreflightError(f"replay service at {address} has no tables")
        table = info.tables[0]
        if spec is not None and table.spec.fields:
            theirs = {f.name: f for f in TableSpec.from_proto(table.spec).fields}
            ours = {f.name: f for f in spec.fields}
            diff = sorted(n for n in theirs.keys() | ours.keys() if theirs.get(n) != ours.get(n))
            if diff:
                raise PreflightError(f"replay service at {address}: table {table.name} holds sequences of another "
                                     f"shape than this config's (fields {diff[:4]} differ)")
        return table
    finally:
        channel.close()
