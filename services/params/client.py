"""Clients of the ParameterService.

ParameterClient is the plain RPC. VariableClient is what actors and evaluators hold (the
Acme pattern): fetches run on a background thread, at most one at a time, and the caller
only ever picks up a finished answer, so a slow or restarting learner never stalls a
rollout; the caller keeps acting with the parameters it has.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
import logging
import threading
import time

import grpc

from services.params import codec
from services.params.server import SERVICE_NAME
from services.proto_gen.decadqn.v1 import params_pb2
from services.replay.tensors import from_map
from services.rpc import grpc_common

log = logging.getLogger(__name__)


@dataclass
class Answer:
    version: int
    epoch: int
    params: dict | None  # tree of read-only numpy arrays; None: nothing newer than asked
    num_agents: int
    shared: bool
    env_steps: int
    grad_steps: int
    finished: bool


class ParameterClient(grpc_common.ChannelClient):
    def __init__(self, target: str, **options):
        """options: token, token_file, root_cert, server_name, timeout (10 s), max_message_bytes."""
        super().__init__(target, **options)
        self._get = self._channel.unary_unary(
            f"/{SERVICE_NAME}/GetParameters",
            request_serializer=params_pb2.GetParametersRequest.SerializeToString,
            response_deserializer=params_pb2.GetParametersResponse.FromString)

    def get(self, newer_than: int = -1, epoch: int = 0, timeout: float | None = None) -> Answer:
        """Parameters newer than `newer_than` of learner epoch `epoch`, or an Answer whose
        params is None. Raises grpc.RpcError (UNAVAILABLE while the learner is away)."""
        r = self._get(params_pb2.GetParametersRequest(newer_than=newer_than, epoch=epoch),
                      timeout=timeout or self.timeout)
        params = codec.unflatten(from_map(r.params)) if len(r.params) else None
        return Answer(r.version, r.epoch, params, r.num_agents, r.shared, r.env_steps, r.grad_steps, r.finished)


class VariableClient:
    """Non-blocking, at-most-one-in-flight parameter fetches.

    `resolve()` returns the service address; it is asked again after a failed fetch, so a
    learner that came back elsewhere (a new port, another node) is found again."""

    def __init__(self, resolve: Callable[[], str], *, token: str | None = None, timeout: float = 10.0, **tls):
        """tls: root_cert (and server_name), as ParameterClient takes them."""
        self._resolve, self._token, self._timeout, self._tls = resolve, token, timeout, tls
        self._client: ParameterClient | None = None
        self._lock = threading.Lock()
        self._in_flight = False
        self._fresh: Answer | None = None
        self.version, self.epoch = -1, 0
        self.last: Answer | None = None  # the latest answer, with or without parameters
        self.errors = 0
        self.fetches = 0

    def _connect(self) -> ParameterClient:
        if self._client is None:
            self._client = ParameterClient(self._resolve(), token=self._token, timeout=self._timeout, **self._tls)
        return self._client

    def fetch(self) -> Answer:
        """One synchronous fetch (used once at start, to act with real parameters)."""
        answer = self._connect().get(self.version, self.epoch)
        self._take(answer, for_take=False)
        return answer

    def _take(self, answer: Answer, for_take: bool = True) -> None:
        with self._lock:
            self.last = answer
            self.fetches += 1
            if answer.params is not None:
                if for_take:
                    self._fresh = answer
                else:  # the caller of fetch() has it already
                    self._fresh = None
                self.version, self.epoch = answer.version, answer.epoch

    def request(self) -> bool:
        """Start a background fetch unless one is running; True if one was started."""
        with self._lock:
            if self._in_flight:
                return False
            self._in_flight = True
        threading.Thread(target=self._fetch_in_background, name="param-fetch", daemon=True).start()
        return True

    def _fetch_in_background(self) -> None:
        try:
            self._take(self._connect().get(self.version, self.epoch))
        except grpc.RpcError as err:
            self.errors += 1
            log.info("parameter fetch from %s failed: %s", getattr(self._client, "target", "?"), err.code().name)
            self.reset()
        except (OSError, RuntimeError, ValueError) as err:  # e.g. the address could not be resolved
            self.errors += 1
            log.info("parameter fetch failed: %s", err)
            self.reset()
        finally:
            with self._lock:
                self._in_flight = False

    def reset(self) -> None:
        """Forget the connection (after a failure): the next fetch resolves the address again."""
        client, self._client = self._client, None
        if client is not None:
            client.close()
        time.sleep(0.2)  # no tight retry loop against a learner that is restarting

    def take(self) -> Answer | None:
        """The parameters fetched since the last take(), if any (never blocks)."""
        with self._lock:
            fresh, self._fresh = self._fresh, None
            return fresh

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
