"""Bearer-token auth, TLS, the loopback-only default and the standard health service."""
import datetime
import ipaddress
from pathlib import Path
import shutil
import stat
import subprocess

from ci_deps import missing_dependency
import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
import pytest
from replaytest_utils import SMALL, ServerProcess, batch_of, run_cli, spec_file, status_of

from services.replay.client import ReplayClient
from services.rpc.grpc_common import load_token

pytestmark = pytest.mark.timeout(600)
UNAUTH = grpc.StatusCode.UNAUTHENTICATED


def _self_signed(tmp_path, name):
    """A self-signed certificate for localhost / 127.0.0.1: with `cryptography` (here through
    google-auth, a Ray dependency) or else the openssl command."""
    cert_path, key_path = tmp_path / f"{name}.crt", tmp_path / f"{name}.key"
    try:
        from cryptography import x509  # noqa: F401
    except ImportError:
        if shutil.which("openssl") is None:
            missing_dependency("the cryptography package (and openssl)",
                               "cryptography is a pinned test dependency: `make install` (constraints.txt)")
        subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                        "-nodes", "-days", "1", "-subj", "/CN=localhost", "-keyout", str(key_path),
                        "-out", str(cert_path), "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
                       check=True, capture_output=True, timeout=30)
        return str(cert_path), str(key_path)
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), True)
            .sign(key, hashes.SHA256()))
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    return str(cert_path), str(key_path)


def _health(channel, service=""):
    stub = health_pb2_grpc.HealthStub(channel)
    return stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=60).status


@pytest.mark.subprocess  # replay server processes (ServerProcess, run_cli)
def test_bearer_token_is_required_on_every_method(tmp_path):
    token_file = tmp_path / "token"
    token_file.write_text("s3cret-token\n")
    with ServerProcess("--spec", spec_file(tmp_path, SMALL), "--token-file", str(token_file),
                       "--checkpoint-dir", str(tmp_path / "ck"), "--log-level", "WARNING") as server:
        for token in (None, "wrong", "s3cret-token-but-longer", "s3cret-toke"):
            with ReplayClient(server.target, token=token, timeout=60, retries=1) as client:
                assert status_of(client.info) == UNAUTH
                assert status_of(lambda: client.insert(batch_of([1], SMALL))) == UNAUTH
                assert status_of(lambda: client.sample_batch(1)) == UNAUTH
                assert status_of(client.checkpoint) == UNAUTH
        # "Bearer" must be spelled out; a bare token in the header is refused too.
        channel = grpc.insecure_channel(server.target)
        info = channel.unary_unary("/decadqn.v1.ReplayService/Info")
        with pytest.raises(grpc.RpcError) as err:
            info(b"", metadata=[("authorization", "s3cret-token")], timeout=60)
        assert err.value.code() == UNAUTH
        assert _health(channel) == health_pb2.HealthCheckResponse.SERVING  # probes need no token
        channel.close()
        with ReplayClient(server.target, token_file=str(token_file), timeout=60) as client:
            client.insert(batch_of([1, 2], SMALL))
            assert client.info().size == 2
            assert client.checkpoint().inserts == 2


def test_token_comes_from_env_or_file(tmp_path, monkeypatch):
    monkeypatch.setenv("DECADQN_TOKEN", "from-env")
    assert load_token() == "from-env"
    (tmp_path / "t").write_text("from-file\n")
    assert load_token(tmp_path / "t") == "from-file"
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValueError):
        load_token(tmp_path / "empty")
    monkeypatch.delenv("DECADQN_TOKEN")
    assert load_token() is None


@pytest.mark.subprocess
def test_public_bind_needs_a_token_and_tls_or_an_explicit_plaintext(tmp_path):
    result = run_cli("--host", "0.0.0.0", "--port", "0", "--no-auth")
    assert result.returncode == 2 and "without a token" in result.stderr
    # It served plaintext beyond loopback with only a warning.
    result = run_cli("--host", "0.0.0.0", "--port", "0", env={"DECADQN_TOKEN": "t0ken"})
    assert result.returncode == 2 and "in plaintext" in result.stderr and "--plaintext" in result.stderr
    cert, key = _self_signed(tmp_path, "server")
    with ServerProcess("--host", "0.0.0.0", "--tls-cert", cert, "--tls-key", key,
                       env={"DECADQN_TOKEN": "t0ken"}) as server:
        # With TLS on, no warning that suggests TLS (it made it hard to tell whether TLS was on).
        assert "replay: tls" in server.output and "plaintext" not in server.output, server.output
    with ServerProcess("--host", "0.0.0.0", "--plaintext", env={"DECADQN_TOKEN": "t0ken"}) as server:
        assert "in plaintext (a trusted network" in server.output, server.output
        port = server.port
        with ReplayClient(f"127.0.0.1:{port}", token="t0ken", timeout=60) as client:
            assert client.info().size == 0
        with ReplayClient(f"127.0.0.1:{port}", timeout=60, retries=1) as client:
            assert status_of(client.info) == UNAUTH


@pytest.mark.subprocess
def test_tls_with_a_self_signed_certificate_and_health(tmp_path):
    cert, key = _self_signed(tmp_path, "server")
    other_cert, _ = _self_signed(tmp_path, "other")
    with ServerProcess("--spec", spec_file(tmp_path, SMALL), "--tls-cert", cert, "--tls-key", key,
                       "--log-level", "WARNING", env={"DECADQN_TOKEN": "tls-token"}) as server:
        assert "replay: tls, token auth" in server.output
        with ReplayClient(server.target, root_cert=cert, token="tls-token", timeout=60) as client:
            client.insert(batch_of([1, 2, 3], SMALL))
            assert sorted(client.sample_batch(3)["param_version"]) == [1, 2, 3]
        with ReplayClient(f"localhost:{server.port}", root_cert=cert, token="tls-token", timeout=60) as client:
            assert client.info().size == 3
        for kwargs in ({}, {"root_cert": other_cert}):                # plaintext, or a CA it doesn't trust
            # A long deadline: the refusal comes with the failed handshake, and a short one could
            # expire first on a loaded machine (DEADLINE_EXCEEDED instead of UNAVAILABLE).
            with ReplayClient(server.target, token="tls-token", timeout=60, retries=1, **kwargs) as client:
                assert status_of(client.info) == grpc.StatusCode.UNAVAILABLE
        with open(cert, "rb") as f:
            channel = grpc.secure_channel(server.target, grpc.ssl_channel_credentials(f.read()))
        assert _health(channel) == health_pb2.HealthCheckResponse.SERVING
        assert _health(channel, "decadqn.v1.ReplayService") == health_pb2.HealthCheckResponse.SERVING
        channel.close()


@pytest.mark.subprocess
def test_health_serving_on_plaintext_loopback():
    with ServerProcess("--log-level", "WARNING") as server:
        channel = grpc.insecure_channel(server.target)
        assert _health(channel) == health_pb2.HealthCheckResponse.SERVING
        assert _health(channel, "decadqn.v1.ReplayService") == health_pb2.HealthCheckResponse.SERVING
        with pytest.raises(grpc.RpcError) as err:
            _health(channel, "no.such.Service")
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
        channel.close()


@pytest.mark.subprocess
def test_a_standalone_server_without_a_token_generates_one_in_a_private_file(tmp_path):
    """Before: no token on loopback meant no auth, so any local user could insert and sample."""
    env = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    with ServerProcess("--spec", spec_file(tmp_path, SMALL), "--auth", "--log-level", "WARNING", env=env) as server:
        line = next(l for l in server.lines if l.startswith("replay: "))
        assert "token auth" in line and "token in " in line, line
        path = Path(line.split("token in ", 1)[1].split(" (", 1)[0])
        assert path.is_relative_to(tmp_path / "cache" / "decadqn" / "secrets")
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
        with ReplayClient(server.target, timeout=60, retries=1) as anonymous:
            assert status_of(anonymous.info) == grpc.StatusCode.UNAUTHENTICATED
        with ReplayClient(server.target, token_file=str(path), timeout=60) as client:
            client.insert(batch_of([1], SMALL))
            assert client.info().size == 1
        assert server.stop() == 0
    assert not path.exists(), "the token file outlives the server"
