"""What every decadqn gRPC service and client shares: message limits, bearer-token auth,
TLS, health, bind-address policy and retries. Used by the replay service and by the
parameter service, so both behave the same towards operators and clients."""
from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
import hmac
import ipaddress
import logging
import os
from pathlib import Path
import random
import time
from typing import TypeVar

import grpc

log = logging.getLogger(__name__)

TOKEN_ENV = "DECADQN_TOKEN"
# gRPC's default receive limit (4 MiB) is smaller than one learner batch of OvercookedV2
# sequences (128 x 112 KB = 14 MB): both ends raise it explicitly to the same value.
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024
# Health probes (Kubernetes, load balancers) cannot send a token; the health service
# reveals nothing but SERVING / NOT_SERVING.
AUTH_EXEMPT_PREFIXES = ("/grpc.health.v1.Health/",)

T = TypeVar("T")


def channel_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> list[tuple[str, int]]:
    """Options for both servers and channels: message limits and keepalive, so a
    long-lived stream (a writer, a sample stream) notices a dead peer."""
    return [
        ("grpc.max_send_message_length", max_message_bytes),
        ("grpc.max_receive_message_length", max_message_bytes),
        ("grpc.keepalive_time_ms", 20_000),
        ("grpc.keepalive_timeout_ms", 10_000),
        ("grpc.keepalive_permit_without_calls", 1),
        ("grpc.http2.max_pings_without_data", 0),
        ("grpc.http2.min_ping_interval_without_data_ms", 10_000),
    ]


def server_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> list[tuple[str, int]]:
    """channel_options plus an exclusive port: gRPC turns SO_REUSEPORT on by default, and
    then a second server asked for a live one's port gets it and the kernel splits new
    connections between the two (a restarted replay would silently share its port with a
    stale one instead of taking a free port)."""
    return [*channel_options(max_message_bytes), ("grpc.so_reuseport", 0)]


def load_token(token_file: str | os.PathLike | None = None, env: str = TOKEN_ENV) -> str | None:
    """The bearer token from token_file if given, else from the environment; None if neither.
    A token file that is given but missing or empty is an error, never "no auth"."""
    if token_file is not None:
        token = Path(token_file).read_text().strip()
        if not token:
            raise ValueError(f"token file {token_file} is empty")
        return token
    token = os.environ.get(env, "").strip()
    return token or None


def is_loopback(host: str) -> bool:
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name might resolve anywhere: treat it as public


def split_host_port(address: str) -> tuple[str, str]:
    """("host", "port") of "host:port" or "[v6]:port"; brackets stripped."""
    host, _, port = address.rpartition(":")
    return host.strip("[]"), port


def check_bind(host: str, token: str | None, tls: bool = False, plaintext: bool = False) -> None:
    """Refuse to expose a service beyond this machine without a token, or without TLS
    unless `plaintext` says the network is trusted (the token travels in every call)."""
    if is_loopback(host):
        return
    if not token:
        raise PermissionError(
            f"refusing to bind {host!r} (not a loopback address) without a token: "
            f"set {TOKEN_ENV} or pass --token-file"
        )
    if not tls and not plaintext:
        raise PermissionError(
            f"refusing to serve {host!r} (not a loopback address) in plaintext: the token and every "
            "message would cross the network in clear. Give a TLS certificate and key (--tls-cert/--tls-key, "
            "services.tls_cert/tls_key), or say the network is trusted (--plaintext, services.plaintext=true)")
    if not tls:
        log.warning("serving %s in plaintext (a trusted network, as configured): the token travels in clear", host)


def host_port(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"


class BearerTokenInterceptor(grpc.ServerInterceptor):
    """Rejects every call whose metadata lacks `authorization: Bearer <token>` with
    UNAUTHENTICATED, before the handler runs or reads a request."""

    def __init__(
        self,
        token: str,
        exempt_prefixes: Sequence[str] = AUTH_EXEMPT_PREFIXES,
        on_reject: Callable[[str], None] | None = None,
    ):
        if not token:
            raise ValueError("BearerTokenInterceptor needs a non-empty token")
        self._expected = f"Bearer {token}".encode()
        self._exempt = tuple(exempt_prefixes)
        self._on_reject = on_reject

    def _authorized(self, metadata: Iterable[tuple[str, str | bytes]] | None) -> bool:
        for key, value in metadata or ():
            if key == "authorization":
                given = value.encode() if isinstance(value, str) else value
                # Constant time, so the token cannot be guessed byte by byte from latency.
                return hmac.compare_digest(given, self._expected)
        return False

    def intercept_service(self, continuation, handler_call_details):
        method = handler_call_details.method
        if method.startswith(self._exempt) or self._authorized(handler_call_details.invocation_metadata):
            return continuation(handler_call_details)
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        if self._on_reject is not None:
            self._on_reject(method)
        return _deny(handler)


def _deny(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    def abort(_request, context):
        context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or invalid bearer token")

    kinds = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (False, True): grpc.unary_stream_rpc_method_handler,
        (True, False): grpc.stream_unary_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
    }
    make = kinds[(handler.request_streaming, handler.response_streaming)]
    return make(abort, request_deserializer=handler.request_deserializer,
                response_serializer=handler.response_serializer)


class _TokenMetadata(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """Adds the bearer token to every call. Works on plaintext loopback channels too,
    where gRPC's call credentials would refuse to send it."""

    def __init__(self, token: str):
        self._pair = ("authorization", f"Bearer {token}")

    def _details(self, details):
        metadata = [*(details.metadata or ()), self._pair]
        return _CallDetails(details.method, details.timeout, metadata, details.credentials,
                            details.wait_for_ready, getattr(details, "compression", None))

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_unary_stream(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_stream_unary(self, continuation, details, request_iterator):
        return continuation(self._details(details), request_iterator)

    def intercept_stream_stream(self, continuation, details, request_iterator):
        return continuation(self._details(details), request_iterator)


class _CallDetails(grpc.ClientCallDetails):
    def __init__(self, method, timeout, metadata, credentials, wait_for_ready, compression):
        self.method, self.timeout, self.metadata = method, timeout, metadata
        self.credentials, self.wait_for_ready, self.compression = credentials, wait_for_ready, compression


def server_credentials(cert_file: str | os.PathLike, key_file: str | os.PathLike) -> grpc.ServerCredentials:
    return grpc.ssl_server_credentials([(Path(key_file).read_bytes(), Path(cert_file).read_bytes())])


def open_channel(
    target: str,
    *,
    token: str | None = None,
    root_cert: str | os.PathLike | bytes | None = None,
    server_name: str | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> grpc.Channel:
    """A channel to a decadqn service: TLS when root_cert is given (PEM path or bytes),
    the bearer token on every call when token is given. server_name overrides the name
    checked against the certificate (e.g. when dialling an IP with a cert for a host name)."""
    options: list[tuple[str, object]] = list(channel_options(max_message_bytes))
    if root_cert is not None:
        pem = root_cert if isinstance(root_cert, bytes) else Path(root_cert).read_bytes()
        if server_name:
            options.append(("grpc.ssl_target_name_override", server_name))
        channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates=pem), options)
    else:
        channel = grpc.insecure_channel(target, options)
    if token:
        channel = grpc.intercept_channel(channel, _TokenMetadata(token))
    return channel


class ChannelClient:
    """What every decadqn client holds: one channel (TLS and bearer token as open_channel),
    a default deadline, and close / context-manager / wait_ready."""

    def __init__(self, target: str, *, token: str | None = None, token_file: str | None = None,
                 root_cert: str | bytes | None = None, server_name: str | None = None, timeout: float = 10.0,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES):
        self.target, self.timeout = target, timeout
        self._channel = open_channel(target, token=token or load_token(token_file), root_cert=root_cert,
                                     server_name=server_name, max_message_bytes=max_message_bytes)

    def wait_ready(self, timeout: float | None = None) -> None:
        """Block until the channel connects (raises grpc.FutureTimeoutError)."""
        grpc.channel_ready_future(self._channel).result(timeout=timeout or self.timeout)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def add_health(server: grpc.Server, service_names: Iterable[str]):
    """Register grpc.health.v1 reporting SERVING for the overall server ("") and each service.
    Returns the servicer so the caller can flip it to NOT_SERVING while shutting down."""
    from grpc_health.v1 import health, health_pb2, health_pb2_grpc

    servicer = health.HealthServicer()
    for name in ("", *service_names):
        servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    health_pb2_grpc.add_HealthServicer_to_server(servicer, server)
    return servicer


RETRYABLE = frozenset({grpc.StatusCode.UNAVAILABLE})
# What grpc's server answers when every slot of maximum_concurrent_rpcs is taken: a busy
# server, worth retrying, unlike our own RESOURCE_EXHAUSTED (a request over a limit).
_BUSY = "Concurrent RPC limit exceeded"


def is_retryable(err: grpc.RpcError) -> bool:
    """UNAVAILABLE (a server restarting, a connection refused), or a server at its limit
    of concurrent calls: both pass with time, so the client backs off and tries again."""
    code = err.code()
    if code in RETRYABLE:
        return True
    return code == grpc.StatusCode.RESOURCE_EXHAUSTED and _BUSY in (err.details() or "")


def backoff_delays(attempts: int, base_s: float = 0.1, max_s: float = 5.0) -> Iterable[float]:
    """Exponential backoff with full jitter, so reconnecting clients do not stampede."""
    for i in range(attempts):
        yield random.uniform(0, min(max_s, base_s * 2**i))


def with_retries(call: Callable[[], T], attempts: int = 5, base_s: float = 0.1, max_s: float = 5.0) -> T:
    """Run call(); retry what is_retryable() with backoff. Every other status is the
    caller's to handle."""
    delays = iter(backoff_delays(attempts - 1, base_s, max_s))
    while True:
        try:
            return call()
        except grpc.RpcError as err:
            delay = next(delays, None)
            if not is_retryable(err) or delay is None:
                raise
            log.info("retrying after %s in %.2fs", err.code().name, delay)
            time.sleep(delay)
