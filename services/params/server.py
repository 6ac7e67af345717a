"""The ParameterService, served from inside the learner process.

publish() encodes the parameters once; every pull of that version sends the same bytes,
so many actors polling cost the learner no more than one serialization per version.
Auth, health, TLS and message limits are those of the replay service (grpc_common).
"""
from __future__ import annotations

from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
import logging
import random
import threading

import grpc

from services.params import codec
from services.proto_gen.decadqn.v1 import params_pb2
from services.replay.tensors import fill_map
from services.rpc import grpc_common

log = logging.getLogger(__name__)

SERVICE_NAME = "decadqn.v1.ParameterService"


def _identity(data: bytes) -> bytes:
    return data


class ParameterServer:
    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, token: str | None = None,
                 tls_cert: str | None = None, tls_key: str | None = None, plaintext: bool = False,
                 max_message_bytes: int = grpc_common.DEFAULT_MAX_MESSAGE_BYTES, workers: int = 16):
        grpc_common.check_bind(host, token, bool(tls_cert), plaintext)
        if bool(tls_cert) != bool(tls_key):
            raise ValueError("TLS needs both a certificate and a key")
        self.host, self.requested_port, self.token = host, port, token
        self.tls_cert, self.tls_key = tls_cert, tls_key
        self.max_message_bytes, self.workers = max_message_bytes, workers
        # Random, so a restarted learner is told apart from its previous incarnation.
        self.epoch = random.getrandbits(63) or 1
        self._lock = threading.Lock()
        self._version = -1
        self._encoded: bytes | None = None
        self._num_agents, self._shared = 0, False
        self._progress = {"env_steps": 0, "grad_steps": 0, "finished": False}
        self.pulls = 0  # answers that carried parameters
        self._grpc: grpc.Server | None = None
        self._health = None
        self.port: int | None = None

    # -- learner side --------------------------------------------------------------
    def publish(self, agent_params: Mapping, version: int, *, num_agents: int, shared: bool,
                env_steps: int | None = None, grad_steps: int | None = None) -> int:
        """Make `agent_params` (a tree of arrays) the answer for version `version`; returns
        the encoded size in bytes."""
        flat = codec.flatten(agent_params)
        msg = params_pb2.GetParametersResponse(version=version, epoch=self.epoch, num_agents=num_agents,
                                               shared=shared)
        fill_map(msg.params, flat)
        encoded = msg.SerializeToString()
        if len(encoded) > self.max_message_bytes:
            raise ValueError(f"parameters of {len(encoded)} bytes exceed the message limit {self.max_message_bytes}")
        with self._lock:
            self._version, self._encoded = int(version), encoded
            self._num_agents, self._shared = num_agents, shared
            if env_steps is not None:
                self._progress["env_steps"] = int(env_steps)
            if grad_steps is not None:
                self._progress["grad_steps"] = int(grad_steps)
        return len(encoded)

    def set_progress(self, *, env_steps: int | None = None, grad_steps: int | None = None,
                     finished: bool | None = None) -> None:
        with self._lock:
            for k, v in (("env_steps", env_steps), ("grad_steps", grad_steps), ("finished", finished)):
                if v is not None:
                    self._progress[k] = v

    @property
    def version(self) -> int:
        with self._lock:
            return self._version

    # -- RPC -----------------------------------------------------------------------
    def _get(self, request: params_pb2.GetParametersRequest, context) -> bytes:
        with self._lock:
            version, encoded, progress = self._version, self._encoded, dict(self._progress)
            num_agents, shared = self._num_agents, self._shared
        tail = params_pb2.GetParametersResponse(
            env_steps=progress["env_steps"], grad_steps=progress["grad_steps"], finished=progress["finished"],
        ).SerializeToString()
        fresh = encoded is not None and (request.epoch != self.epoch or version > request.newer_than)
        if fresh:
            self.pulls += 1
            # Concatenated protobuf messages merge: the parameters plus the current progress.
            return encoded + tail
        head = params_pb2.GetParametersResponse(version=version, epoch=self.epoch, num_agents=num_agents,
                                                shared=shared).SerializeToString()
        return head + tail

    def start(self) -> int:
        interceptors = [grpc_common.BearerTokenInterceptor(self.token)] if self.token else []
        self._grpc = grpc.server(ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="params-rpc"),
                                 interceptors=interceptors,
                                 options=grpc_common.server_options(self.max_message_bytes),
                                 maximum_concurrent_rpcs=self.workers)
        handler = grpc.method_handlers_generic_handler(SERVICE_NAME, {
            # Looked up per call, so that a test can hold the handler of a started server.
            "GetParameters": grpc.unary_unary_rpc_method_handler(
                lambda request, context: self._get(request, context),
                request_deserializer=params_pb2.GetParametersRequest.FromString,
                response_serializer=_identity),
        })
        self._grpc.add_generic_rpc_handlers((handler,))
        self._health = grpc_common.add_health(self._grpc, [SERVICE_NAME])
        address = grpc_common.host_port(self.host, self.requested_port)
        if self.tls_cert:
            self.port = self._grpc.add_secure_port(address, grpc_common.server_credentials(self.tls_cert, self.tls_key))
        else:
            self.port = self._grpc.add_insecure_port(address)
        if not self.port:
            raise OSError(f"cannot bind {address}")
        self._grpc.start()
        return self.port

    @property
    def address(self) -> str:
        return grpc_common.host_port(self.host, self.port)

    def stop(self, grace: float = 2.0) -> None:
        if self._health is not None:
            self._health.enter_graceful_shutdown()
        if self._grpc is not None:
            self._grpc.stop(grace).wait(grace + 1)
            self._grpc = None

