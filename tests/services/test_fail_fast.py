"""A bad config, an unreachable replay address, a wrong token or a replay of another shape
fail `decadqn train` in seconds, with exit status 2 and a message that names the culprit,
before Ray starts or a run directory is made."""
from __future__ import annotations

import time

import pytest
from svc_helpers import SMOKE, free_port, smoke_cfg

from decadqn_core.envs import make_env
from services import cli
from services.replay.server import ReplayServer, ServerConfig, TableConfig
from services.replay.spec import FieldSpec, TableSpec

pytestmark = pytest.mark.timeout(600)

# services.connect_timeout_s: short where nothing answers (the test waits it out), generous
# where a server is there to answer (a connection made returns at once; a loaded machine may
# take many times longer to make it, and a short limit would fail it as "unreachable").
NOTHING_THERE_S, SERVER_THERE_S = 3, 120
# "In seconds, not after minutes of retries" is checked by what failed (a config check before
# anything is contacted, one connection attempt, no ray.init), not by the clock.

# jaxmarl's first import swaps sys.stderr back to the stream it saw at import time, which
# would hide the CLI's messages from capsys: import it once, before any test captures.
make_env(smoke_cfg().env)


def fails(tmp_path, *sets: str, mode: str = "local", capsys=None,
          connect_timeout: float = NOTHING_THERE_S) -> tuple[str, float]:
    """Run `decadqn train` in this process (the checks run before Ray would start);
    returns (stderr, seconds)."""
    runs = tmp_path / "runs"
    args = ["train", "--mode", mode, "--config", SMOKE, "--set", f"run.run_dir={runs}",
            "--set", f"services.connect_timeout_s={connect_timeout:g}", *[a for s in sets for a in ("--set", s)]]
    started = time.monotonic()
    code = cli.main(args)
    err = capsys.readouterr().err
    elapsed = time.monotonic() - started
    assert code == 2, err
    assert not runs.exists() or not any(runs.iterdir()), "no run directory before the checks pass"
    assert "Traceback" not in err, err
    return err, elapsed


@pytest.mark.parametrize("bad, message", [
    ("services.num_actorz=2", "unknown key services.num_actorz"),
    ("services.cpus.learner=lots", "services.cpus.learner: expected a number"),
    ("train.num_envs=0", "train.num_envs: must be >= 1"),
    ("env.layout=kitchen", "env.layout: unknown layout 'kitchen'"),
    ("services.replay_address=localhost", "services.replay_address: expected host:port"),
])
def test_bad_config_names_the_key(tmp_path, capsys, monkeypatch, bad, message):
    from services.launch import train_cli

    contacted = []
    monkeypatch.setattr(train_cli, "run_distributed", lambda *a, **k: contacted.append(a) or 2)
    err, _ = fails(tmp_path, bad, capsys=capsys)
    assert message in err, err
    assert not contacted, "the config was refused only after the run began to contact its services"


def test_unreachable_replay_address(tmp_path, capsys):
    port = free_port()  # nothing listens there
    err, _ = fails(tmp_path, f"services.replay_address=127.0.0.1:{port}", capsys=capsys)
    # One connection attempt, with services.connect_timeout_s, not reconnect_timeout_s of retries.
    assert f"replay service at 127.0.0.1:{port} is unreachable (no connection within {NOTHING_THERE_S:g}s)" in err, err


@pytest.fixture
def guarded_replay():
    server = ReplayServer(ServerConfig(token="the-right-token"))
    server.start()
    yield server
    server.stop(checkpoint=False)


def test_wrong_token(tmp_path, capsys, guarded_replay):
    token_file = tmp_path / "token"
    token_file.write_text("not-the-token")
    err, _ = fails(tmp_path, f"services.replay_address=127.0.0.1:{guarded_replay.port}",
                   f"services.token_file={token_file}", capsys=capsys, connect_timeout=SERVER_THERE_S)
    assert "rejected the token in services.token_file" in err and "UNAUTHENTICATED" in err, err


def test_missing_token(tmp_path, capsys, guarded_replay):
    err, _ = fails(tmp_path, f"services.replay_address=127.0.0.1:{guarded_replay.port}", capsys=capsys,
                   connect_timeout=SERVER_THERE_S)
    assert "rejected no token" in err and "services.token_file" in err, err


def test_token_file_that_does_not_exist(tmp_path, capsys, guarded_replay):
    err, _ = fails(tmp_path, f"services.replay_address=127.0.0.1:{guarded_replay.port}",
                   f"services.token_file={tmp_path / 'nope'}", capsys=capsys, connect_timeout=SERVER_THERE_S)
    assert "services.token_file" in err and "nope" in err, err


def test_replay_of_another_shape(tmp_path, capsys):
    other = TableSpec((FieldSpec("obs", "float32", (3,)), FieldSpec("valid", "bool", ())))
    server = ReplayServer(ServerConfig(tables=[TableConfig(spec=other)]))
    server.start()
    try:
        err, _ = fails(tmp_path, f"services.replay_address=127.0.0.1:{server.port}", capsys=capsys,
                       connect_timeout=SERVER_THERE_S)
    finally:
        server.stop(checkpoint=False)
    assert "holds sequences of another shape" in err, err


def test_cluster_mode_with_nothing_at_the_ray_address(tmp_path, capsys, monkeypatch):
    # An explicit address: "auto" would find any cluster another user runs on this machine.
    port = free_port()
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
    err, _ = fails(tmp_path, mode="cluster", capsys=capsys)
    # Ray resolves 127.0.0.1 to this node's address.
    assert "cluster mode: the Ray cluster at " in err and f":{port} is unreachable" in err, err
    # Refused by the one socket connect of the probe, before ray.init (which retries for minutes).
    assert "Connection refused" in err, err
    import ray
    assert not ray.is_initialized()


def test_a_replay_beyond_loopback_without_tls_is_refused_before_anything_is_sent(tmp_path, capsys):
    """Local mode checked only the address it binds: a non-loopback services.replay_address
    without TLS passed, and the token and every trajectory went out in clear."""
    err, _ = fails(tmp_path, "services.replay_address=192.0.2.7:50051", capsys=capsys)
    assert "services.replay_address: 192.0.2.7:50051 is not a loopback address and the run has no TLS" in err, err
    assert "services.plaintext=true" in err


def test_the_cluster_probe_speaks_tls_where_ray_does(tmp_path, monkeypatch):
    """probe_cluster used an insecure channel: on a Ray cluster with TLS on (RAY_USE_TLS) its
    handshake failed and cluster mode could not start. A TLS server on 127.0.0.1 stands in
    for the GCS: the probe's channel reaches its health service only by speaking TLS."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    from tls_certs import make_ca_and_server

    from services.launch.preflight import PreflightError
    from services.launch.run_cluster import ray_channel

    certs = make_ca_and_server(tmp_path / "tls", ["127.0.0.1"])
    server = ReplayServer(ServerConfig(tls_cert=certs["cert"], tls_key=certs["key"]))
    port = server.start()
    try:
        def check(timeout=30):
            with ray_channel(f"127.0.0.1:{port}") as channel:
                stub = health_pb2_grpc.HealthStub(channel)
                return stub.Check(health_pb2.HealthCheckRequest(), timeout=timeout).status

        import grpc

        with pytest.raises(grpc.RpcError):
            check(timeout=10)  # plaintext against TLS: no answer
        monkeypatch.setenv("RAY_USE_TLS", "1")
        monkeypatch.setenv("RAY_TLS_SERVER_CERT", certs["cert"])
        monkeypatch.setenv("RAY_TLS_SERVER_KEY", certs["key"])
        monkeypatch.setenv("RAY_TLS_CA_CERT", certs["ca"])
        assert check() == health_pb2.HealthCheckResponse.SERVING
        monkeypatch.setenv("RAY_TLS_CA_CERT", str(tmp_path / "missing.pem"))
        with pytest.raises(PreflightError, match="RAY_USE_TLS is on but its certificates cannot be loaded"):
            check()
    finally:
        server.stop(checkpoint=False)
