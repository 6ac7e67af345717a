"""The replay gRPC server: tables, validation, rate limiting, auth, health, checkpoints, metrics."""
from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
import logging
import os
import queue
import re
import threading
import time
import uuid

import grpc

from services.proto_gen.decadqn.v1 import replay_pb2
from services.replay.checkpoint import Checkpointer, CheckpointError, FencedError
from services.replay.messages import DEFAULT_TABLE, SERVICE_NAME, InsertMessage, decode_insert, encode_sample
from services.replay.metrics import ReplayMetrics
from services.replay.rate_limiter import RateLimiter
from services.replay.spec import TableSpec
from services.replay.table import Cancelled, SpecMismatch, Table, WaitTimeout, WriterFenced
from services.replay.validation import Rejection, validate_insert
from services.rpc import grpc_common

log = logging.getLogger(__name__)

_TABLE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")  # it names a checkpoint directory


@dataclass
class TableConfig:
    name: str = DEFAULT_TABLE
    max_size: int = 10_000
    min_size: int = 1
    samples_per_insert: float | None = None
    error_buffer: float | None = None
    spec: TableSpec | None = None  # None: taken from the first insert
    seed: int | None = None


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 0
    tables: list[TableConfig] = field(default_factory=lambda: [TableConfig()])
    token: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    plaintext: bool = False  # serve a non-loopback host without TLS (a trusted network)
    checkpoint_dir: str | None = None
    checkpoint_interval_s: float = 0.0  # 0: only on request and at shutdown
    checkpoint_keep: int = 2
    metrics_port: int = 0  # 0: no metrics endpoint
    metrics_host: str = "127.0.0.1"
    max_message_bytes: int = grpc_common.DEFAULT_MAX_MESSAGE_BYTES
    max_insert_sequences: int = 4096
    max_batch_size: int = 4096
    workers: int = 64  # every blocked or streaming call holds one
    # What all tables' rings may take together (bytes). A table started without a spec
    # allocates max_size x the first insert's sequence size, a size the client chooses:
    # beyond the budget that insert gets RESOURCE_EXHAUSTED. None: half the machine's memory.
    memory_budget_bytes: int | None = None


class Malformed:
    """Stands in for a request whose bytes did not parse, so the handler can answer
    INVALID_ARGUMENT (a raising deserializer would make gRPC answer INTERNAL)."""

    def __init__(self, error: Exception):
        self.error = error


_END = object()


class ShuttingDown(Exception):
    pass


def _read_ahead(requests: Iterator, depth: int, stopping: threading.Event) -> Iterator:
    """Receive the next requests on a thread of their own while this one stores the
    current one: gRPC asks the transport for a message only when the iterator is advanced,
    so without this the receive and the store would take turns. Raises ShuttingDown when
    the server stops while the client is idle, so the client reconnects instead of the
    server waiting out its grace period."""
    q: queue.Queue = queue.Queue(depth)
    stopped = threading.Event()

    def put(item) -> bool:
        while not stopped.is_set():
            try:
                q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def pump() -> None:
        try:
            for request in requests:
                if not put(request):
                    return
            put(_END)
        except Exception as err:  # noqa: BLE001 - handed to the handler thread, which re-raises it
            put(err)

    threading.Thread(target=pump, name="replay-insert-recv", daemon=True).start()
    try:
        while True:
            try:
                item = q.get(timeout=0.2)
            except queue.Empty:
                if stopping.is_set():
                    raise ShuttingDown from None
                continue
            if item is _END:
                return
            if isinstance(item, Exception):
                raise item
            yield item
    finally:
        stopped.set()


def _safe(parse):
    def parse_or_mark(data: bytes):
        try:
            return parse(data)
        except Exception as err:  # noqa: BLE001 - any parser failure means "malformed", never a crash
            return Malformed(err)
    return parse_or_mark


class ReplayServicer:
    """The ReplayService methods. Registered by handlers() with the fast codecs of
    messages.py for the bulk messages and the generated classes for the rest."""

    def __init__(self, server: "ReplayServer"):
        self._s = server

    def handlers(self) -> grpc.GenericRpcHandler:
        pb = replay_pb2
        return grpc.method_handlers_generic_handler(SERVICE_NAME, {
            "Insert": grpc.stream_stream_rpc_method_handler(
                self.Insert, request_deserializer=_safe(decode_insert),
                response_serializer=pb.InsertResponse.SerializeToString),
            "Sample": grpc.unary_stream_rpc_method_handler(  # Sample yields encoded bytes
                self.Sample, request_deserializer=_safe(pb.SampleRequest.FromString)),
            "Info": grpc.unary_unary_rpc_method_handler(
                self.Info, request_deserializer=_safe(pb.InfoRequest.FromString),
                response_serializer=pb.InfoResponse.SerializeToString),
            "Checkpoint": grpc.unary_unary_rpc_method_handler(
                self.Checkpoint, request_deserializer=_safe(pb.CheckpointRequest.FromString),
                response_serializer=pb.CheckpointResponse.SerializeToString),
        })

    def _check_parsed(self, request, context) -> None:
        if isinstance(request, Malformed):
            self._reject(context, Rejection(grpc.StatusCode.INVALID_ARGUMENT, "malformed",
                                            f"request does not parse: {request.error}"))

    # -- helpers -------------------------------------------------------------------
    def _table(self, name: str, context) -> Table:
        table = self._s.tables.get(name or DEFAULT_TABLE)
        if table is None:
            self._reject(context, Rejection(grpc.StatusCode.NOT_FOUND, "unknown_table",
                                            f"no table {name!r}; tables: {sorted(self._s.tables)}"))
        return table

    def _reject(self, context, rejection: Rejection):
        self._s.metrics.rejected.labels(rejection.reason).inc()
        context.abort(rejection.code, rejection.message)

    @staticmethod
    def _deadline(context, timeout_ms: int) -> float | None:
        now = time.monotonic()
        limits = []
        remaining = context.time_remaining()
        if remaining is not None:
            limits.append(now + remaining)
        if timeout_ms:
            limits.append(now + timeout_ms / 1000)
        return min(limits) if limits else None

    def _wait_failed(self, context, table: Table, err: Exception):
        if isinstance(err, WaitTimeout):
            self._s.metrics.rejected.labels("deadline").inc()
            context.abort(grpc.StatusCode.DEADLINE_EXCEEDED, str(err))
        if context.is_active():  # the table closed under a live caller: tell it to retry elsewhere/later
            context.abort(grpc.StatusCode.UNAVAILABLE, f"table {table.name}: server shutting down")

    # -- RPCs ----------------------------------------------------------------------
    def Insert(self, request_iterator, context):
        try:
            for request in _read_ahead(request_iterator, 2, self._s.stopping):
                response = self._insert_one(request, context)
                if response is None:
                    return
                yield response
        except ShuttingDown:
            context.abort(grpc.StatusCode.UNAVAILABLE, "server shutting down")

    def _insert_one(self, request: InsertMessage, context) -> replay_pb2.InsertResponse | None:
        """Validate and store one request; None when the client left while it waited."""
        started = time.perf_counter()
        if self._s.fenced:
            self._reject(context, Rejection(grpc.StatusCode.UNAVAILABLE, "fenced", self._s.fenced))
        self._check_parsed(request, context)
        table = self._table(request.table, context)
        try:
            spec, settled = self._spec_for(table, request)
            arrays, count = validate_insert(spec, request.fields, self._s.config.max_insert_sequences)
            reason = table.limiter.never_admits("insert", count)
            if reason:
                raise Rejection(grpc.StatusCode.INVALID_ARGUMENT, "rate_limit_config", f"table {table.name}: {reason}")
            if not settled:  # adopt, or find that a concurrent first insert set another spec
                table.adopt_spec(spec, self._s.admit_allocation)
        except Rejection as err:
            self._reject(context, err)
        except SpecMismatch as err:  # another first insert set a different spec meanwhile
            self._reject(context, Rejection(grpc.StatusCode.INVALID_ARGUMENT, "spec_mismatch", str(err)))
        try:
            first_key, size, waited, duplicate = table.insert(
                arrays, count, self._deadline(context, request.timeout_ms), context.is_active,
                (request.writer_id, request.sequence_number))
        except (WaitTimeout, Cancelled) as err:
            self._wait_failed(context, table, err)
            return None
        except WriterFenced as err:
            self._reject(context, Rejection(grpc.StatusCode.FAILED_PRECONDITION, "writer_fenced", str(err)))
        m, name = self._s.metrics, table.name
        durable = table.durable_number(request.writer_id, self._s.persistent) if request.writer_id else 0
        if duplicate:
            m.duplicates.labels(name).inc(count)
            return replay_pb2.InsertResponse(first_key=first_key, count=count, table_size=size, duplicate=True,
                                             durable_number=durable, server_id=self._s.server_id)
        m.inserted.labels(name).inc(count)
        m.inserted_bytes.labels(name).inc(count * spec.sequence_nbytes)
        m.size.labels(name).set(size)
        m.cursor.labels(name).set(table.limiter.cursor)
        m.blocked.labels(name, "insert").inc(waited)
        m.insert_latency.labels(name).observe(time.perf_counter() - started)
        if request.writer_id:
            m.writer_gaps.labels(name).set(table.writer_gaps())
        return replay_pb2.InsertResponse(first_key=first_key, count=count, table_size=size, durable_number=durable,
                                         server_id=self._s.server_id)

    @staticmethod
    def _spec_for(table: Table, request: InsertMessage) -> tuple[TableSpec, bool]:
        """(the spec to check this request against, whether it is already the table's). A
        spec that is not yet the table's is adopted (under the table's lock) only once the
        data passes."""
        current = table.spec  # read once: a concurrent first insert may set it meanwhile
        try:
            if request.spec is not None and request.spec.fields:
                given = TableSpec.from_proto(request.spec)
            elif current is not None:
                return current, True
            else:
                return TableSpec.infer(request.fields), False
        except ValueError as err:  # TensorError included
            raise Rejection(grpc.StatusCode.INVALID_ARGUMENT, "spec", f"invalid spec: {err}") from err
        if current is not None and given != current:
            raise Rejection(grpc.StatusCode.INVALID_ARGUMENT, "spec_mismatch",
                            f"table {table.name}: request spec {given.to_dicts()} differs from the table's "
                            f"{current.to_dicts()}")
        return given, current is not None

    def Sample(self, request: replay_pb2.SampleRequest, context):
        self._check_parsed(request, context)
        if request.expect_server_id and request.expect_server_id != self._s.server_id:
            self._reject(context, Rejection(grpc.StatusCode.ABORTED, "another_server",
                                            f"this replay started as {self._s.server_id}, not the "
                                            f"{request.expect_server_id} the caller met: ask Info again"))
        table = self._table(request.table, context)
        size = request.batch_size
        limit = self._s.config.max_batch_size
        if size == 0:
            self._reject(context, Rejection(grpc.StatusCode.INVALID_ARGUMENT, "batch_size", "batch_size must be >= 1"))
        if size > limit:
            self._reject(context, Rejection(grpc.StatusCode.RESOURCE_EXHAUSTED, "too_large",
                                            f"batch_size {size} exceeds the limit {limit}"))
        reason = table.limiter.never_admits("sample", size)
        if reason:
            self._reject(context, Rejection(grpc.StatusCode.INVALID_ARGUMENT, "rate_limit_config",
                                            f"table {table.name}: {reason}"))
        m, name, sent = self._s.metrics, table.name, 0
        while request.num_batches == 0 or sent < request.num_batches:
            if self._s.stopping.is_set():
                context.abort(grpc.StatusCode.UNAVAILABLE, "server shutting down")
            # Checked per batch: a table without a spec yet may get one while this stream waits.
            if table.spec is not None and size * table.spec.sequence_nbytes > self._s.config.max_message_bytes:
                self._reject(context, Rejection(
                    grpc.StatusCode.RESOURCE_EXHAUSTED, "too_large",
                    f"batch of {size} x {table.spec.sequence_nbytes} bytes exceeds the message limit "
                    f"{self._s.config.max_message_bytes}"))
            started = time.perf_counter()
            try:
                response, _, _, waited = table.sample(size, self._deadline(context, request.timeout_ms),
                                                      context.is_active, _encode_rows)
            except (WaitTimeout, Cancelled) as err:
                self._wait_failed(context, table, err)
                return
            m.sampled.labels(name).inc(size)
            m.sampled_bytes.labels(name).inc(size * table.spec.sequence_nbytes)
            m.cursor.labels(name).set(table.limiter.cursor)
            m.blocked.labels(name, "sample").inc(waited)
            m.sample_latency.labels(name).observe(time.perf_counter() - started)
            yield response
            sent += 1

    def Info(self, request: replay_pb2.InfoRequest, context) -> replay_pb2.InfoResponse:
        self._check_parsed(request, context)
        tables = [self._table(request.table, context)] if request.table else list(self._s.tables.values())
        fence = [f for f in request.fence_writer_prefixes if f]
        new = {t.name: bool(set(fence) - t.fenced_writers) for t in tables}
        answer = replay_pb2.InfoResponse(tables=[self._s.info(t, request.writer_id, request.writer_prefix, fence)
                                                 for t in tables])
        for t in tables:
            if new[t.name] and self._s.persistent:
                # Durable before the caller acts on it: a replay restarted from an older
                # checkpoint would let the fenced incarnation store what is being run again.
                try:
                    self._s.checkpoint_table(t)
                except Exception as err:  # noqa: BLE001 - said to the caller, who retries
                    context.abort(grpc.StatusCode.UNAVAILABLE, f"table {t.name}: the fence is set but not yet "
                                  f"durable (checkpoint failed: {err}); ask again")
        return answer

    def Checkpoint(self, request: replay_pb2.CheckpointRequest, context) -> replay_pb2.CheckpointResponse:
        self._check_parsed(request, context)
        if self._s.checkpointer is None:
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, "server started without --checkpoint-dir")
        tables = [self._table(request.table, context)] if request.table else list(self._s.tables.values())
        response = replay_pb2.CheckpointResponse()
        for table in tables:
            try:
                info = self._s.checkpoint_table(table)
            except CheckpointError as err:
                context.abort(grpc.StatusCode.FAILED_PRECONDITION, str(err))
            except OSError as err:
                context.abort(grpc.StatusCode.INTERNAL, f"table {table.name}: checkpoint failed: {err}")
            response.tables.append(info)
        return response


def _encode_rows(buffers, slots, keys, table_size) -> bytes:
    """Encode a SampleResponse straight from the ring rows (runs under the table lock)."""
    rows, batch = [], len(slots)
    for name, buf in buffers.items():
        per_row = buf[:1].nbytes
        flat = memoryview(buf.reshape(-1).view("u1"))
        chunks = [flat[s * per_row:(s + 1) * per_row] for s in slots.tolist()]
        rows.append((name, buf.dtype.name, (batch, *buf.shape[1:]), chunks, batch * per_row))
    return encode_sample(rows, keys, table_size)


def default_memory_budget() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2
    except (ValueError, OSError):
        return 8 * 2**30


def table_info(d: dict) -> replay_pb2.TableInfo:
    lim, stats = d["rate_limiter"], d["stats"]
    info = replay_pb2.TableInfo(
        writers=d["writers"], writer_gaps=d["writer_gaps"],
        name=d["name"], max_size=d["max_size"], size=d["size"], inserts=d["inserts"], samples=d["samples"],
        first_key=d["first_key"], inserted_bytes=stats.inserted_bytes, sampled_bytes=stats.sampled_bytes,
        checkpoints=stats.checkpoints, last_checkpoint_path=stats.last_checkpoint_path,
        rate_limiter=replay_pb2.RateLimiterInfo(
            min_size=lim["min_size"], samples_per_insert=lim["samples_per_insert"] or 0.0,
            error_buffer=lim["error_buffer"] or 0.0, cursor=lim["cursor"],
            min_diff=lim["min_diff"], max_diff=lim["max_diff"],
            insert_blocked_seconds=stats.insert_blocked_s, sample_blocked_seconds=stats.sample_blocked_s,
            insert_waiting=lim["insert_waiting"], sample_waiting=lim["sample_waiting"]),
    )
    if d["spec"] is not None:
        d["spec"].to_proto(info.spec)
    return info


class ReplayServer:
    """Owns the tables and the gRPC server. start() binds and returns the port; stop()
    drains calls and writes a final checkpoint."""

    def __init__(self, config: ServerConfig):
        self.config = config
        grpc_common.check_bind(config.host, config.token, bool(config.tls_cert), config.plaintext)
        if bool(config.tls_cert) != bool(config.tls_key):
            raise ValueError("TLS needs both a certificate and a key")
        self.metrics = ReplayMetrics()
        self.memory_budget = (config.memory_budget_bytes if config.memory_budget_bytes is not None
                              else default_memory_budget())
        self._allocated = 0
        self._budget_lock = threading.Lock()
        self.tables: dict[str, Table] = {}
        for tc in config.tables:
            if not _TABLE_NAME.match(tc.name):
                raise ValueError(f"table name {tc.name!r} must match {_TABLE_NAME.pattern}")
            if tc.name in self.tables:
                raise ValueError(f"duplicate table {tc.name!r}")
            limiter = RateLimiter(tc.min_size, tc.samples_per_insert, tc.error_buffer)
            if tc.spec is not None:
                self._admit(tc.max_size * tc.spec.sequence_nbytes, f"table {tc.name}", ValueError)
            self.tables[tc.name] = Table(tc.name, tc.max_size, limiter, tc.spec, tc.seed)
        self.checkpointer = None
        if config.checkpoint_dir:
            # The epoch is taken before the restore: from here on an older server on this
            # directory can neither checkpoint nor acknowledge durability (checkpoint.py).
            self.checkpointer = Checkpointer(config.checkpoint_dir, config.checkpoint_keep, fence=True)
            for tc, table in zip(config.tables, self.tables.values()):
                self.checkpointer.restore_latest(table)
                if tc.spec is None and table.spec is not None:  # the checkpoint's spec allocated the ring
                    self._admit(table.max_size * table.spec.sequence_nbytes, f"table {tc.name}", ValueError)
        self._saved_at: dict[str, tuple[int, int, int]] = {
            name: (t.limiter.inserts, t.limiter.samples, len(t.fenced_writers)) for name, t in self.tables.items()}
        # Per table: inserts in the newest checkpoint on disk and its time (a restored one counts).
        self._durable_at: dict[str, tuple[int, float]] = {
            name: (t.limiter.inserts, os.path.getmtime(t.stats.last_checkpoint_path))
            for name, t in self.tables.items() if t.stats.last_checkpoint_path}
        for name, table in self.tables.items():
            self.metrics.size.labels(name).set(table.size)
            self.metrics.max_size.labels(name).set(table.max_size)
            self.metrics.cursor.labels(name).set(table.limiter.cursor)
            self.metrics.writer_gaps.labels(name).set(table.writer_gaps())
        self._grpc: grpc.Server | None = None
        self._health = None
        self.fenced: str | None = None  # why, once a newer server took the checkpoint directory
        # Per table: the newest checkpoint attempt's error ("" after a success) and the failures.
        self.checkpoint_errors: dict[str, str] = {}
        self.final_checkpoint_errors: list[str] = []  # what stop()'s last checkpoint could not write
        self.checkpoint_failures: dict[str, int] = {}
        self.server_id = uuid.uuid4().hex
        self.stopping = threading.Event()
        self._ticker: threading.Thread | None = None
        self.port: int | None = None
        self.metrics_port: int | None = None

    def _admit(self, nbytes: int, what: str, error=None) -> None:
        with self._budget_lock:
            if self._allocated + nbytes > self.memory_budget:
                message = (f"{what}: its ring needs {nbytes / 2**20:.1f} MiB, the server's memory budget "
                           f"has {(self.memory_budget - self._allocated) / 2**20:.1f} MiB left of "
                           f"{self.memory_budget / 2**20:.1f} MiB (memory_budget_bytes)")
                if error is not None:
                    raise error(message)
                raise Rejection(grpc.StatusCode.RESOURCE_EXHAUSTED, "memory_budget", message)
            self._allocated += nbytes

    def admit_allocation(self, nbytes: int) -> None:
        """Reserve a spec-less table's ring in the budget, or raise RESOURCE_EXHAUSTED."""
        self._admit(nbytes, "first insert")

    def start(self, any_port_if_taken: bool = False) -> int:
        """Bind and serve; returns the port. any_port_if_taken: when the configured port is
        taken (a restarted replay asking for its previous one), bind a free one instead:
        only the gRPC server is built again, the tables (restored, allocated) stay."""
        try:
            self._serve(self.config.port)
        except (RuntimeError, OSError):
            if not any_port_if_taken or self.config.port == 0:
                raise
            log.warning("port %d is taken; binding a free one", self.config.port)
            self._serve(0)
        cfg = self.config
        if cfg.metrics_port:
            self.metrics_port = self.metrics.serve(cfg.metrics_port, cfg.metrics_host)
        if self.checkpointer and cfg.checkpoint_interval_s > 0:
            self._ticker = threading.Thread(target=self._checkpoint_loop, name="replay-checkpoints", daemon=True)
            self._ticker.start()
        return self.port

    def _serve(self, port: int) -> None:
        cfg = self.config
        interceptors = []
        if cfg.token:
            interceptors.append(grpc_common.BearerTokenInterceptor(
                cfg.token, on_reject=lambda _method: self.metrics.rejected.labels("unauthenticated").inc()))
        self._grpc = grpc.server(
            ThreadPoolExecutor(max_workers=cfg.workers, thread_name_prefix="replay-rpc"),
            interceptors=interceptors, options=grpc_common.server_options(cfg.max_message_bytes),
            maximum_concurrent_rpcs=cfg.workers,
        )
        self._grpc.add_generic_rpc_handlers((ReplayServicer(self).handlers(),))
        self._health = grpc_common.add_health(self._grpc, [SERVICE_NAME])
        address = grpc_common.host_port(cfg.host, port)
        if cfg.tls_cert:
            self.port = self._grpc.add_secure_port(address, grpc_common.server_credentials(cfg.tls_cert, cfg.tls_key))
        else:
            self.port = self._grpc.add_insecure_port(address)
        if not self.port:
            raise OSError(f"cannot bind {address}")
        self._grpc.start()

    @property
    def persistent(self) -> bool:
        """Whether acknowledged inserts become durable on their own: checkpoints at an
        interval. Without, a writer is told its inserts need no resend once stored (it
        could not keep them until a checkpoint that only a request or the stop makes)."""
        return self.checkpointer is not None and self.config.checkpoint_interval_s > 0

    def info(self, table: Table, writer_id: str = "", writer_prefix: str = "",
             fence: list[str] | None = None) -> replay_pb2.TableInfo:
        info = table_info(table.info())
        info.server_id = self.server_id
        info.durable_inserts, info.last_checkpoint_unix = self._durable_at.get(table.name, (0, 0.0))
        info.checkpoint_error = self.checkpoint_errors.get(table.name, "")
        info.checkpoint_failures = self.checkpoint_failures.get(table.name, 0)
        if writer_prefix or fence:
            info.prefix_sequences = table.prefix_sequences(writer_prefix, fence or ())
        account = table.writer_account(writer_id) if writer_id else None
        if writer_id:
            info.writer.writer_id = writer_id
            info.writer.durable_number = table.durable_number(writer_id, self.persistent)
        if account is not None:
            for name, value in account.items():
                setattr(info.writer, name, value)
        return info

    def writer_accounts(self) -> dict[str, dict[str, dict[str, int]]]:
        """Per table, per writer: requests and sequences stored, highest number, gaps."""
        return {name: t.writer_accounts() for name, t in self.tables.items()}

    def checkpoint_table(self, table: Table) -> replay_pb2.TableInfo:
        started = time.monotonic()
        try:
            path, meta = self.checkpointer.save(table)
        except FencedError as err:
            if self.fenced is None:
                log.error("replay fenced: %s; inserts are refused (UNAVAILABLE) so that writers move to the newer "
                          "server and resend there what this one never made durable", err)
            self.fenced = str(err)
            self._checkpoint_failed(table.name, err)
            raise
        except Exception as err:
            self._checkpoint_failed(table.name, err)
            raise
        self.checkpoint_errors[table.name] = ""
        table.mark_durable(meta["writers"])
        self._durable_at[table.name] = (meta["inserts"], meta["created_unix"])
        self._saved_at[table.name] = (meta["inserts"], meta["samples"], len(meta.get("fenced_writers", ())))
        table.stats.checkpoints += 1
        table.stats.last_checkpoint_path = str(path)
        self.metrics.checkpoints.labels(table.name).inc()
        self.metrics.checkpoint_duration.labels(table.name).observe(time.monotonic() - started)
        self.metrics.last_checkpoint.labels(table.name).set(meta["created_unix"])
        info = self.info(table)
        # Counters as stored in the file, not as they are now (samples went on meanwhile).
        info.size, info.inserts, info.samples = meta["size"], meta["inserts"], meta["samples"]
        info.first_key = meta["inserts"] - meta["size"]
        info.rate_limiter.cursor = meta["rate_limiter"]["cursor"]
        info.inserted_bytes, info.sampled_bytes = meta["stats"]["inserted_bytes"], meta["stats"]["sampled_bytes"]
        return info

    def _checkpoint_failed(self, name: str, err: BaseException) -> None:
        self.checkpoint_errors[name] = f"{type(err).__name__}: {err}"
        self.checkpoint_failures[name] = self.checkpoint_failures.get(name, 0) + 1
        self.metrics.checkpoint_failures.labels(name).inc()

    def checkpoint_all(self, only_changed: bool = False) -> list[str]:
        """Checkpoint every table (only_changed: those whose counters moved); returns the
        failures, each said in the log and in Info (checkpoint_error)."""
        failed = []
        for name, table in self.tables.items():
            if table.spec is None:
                continue
            if only_changed and self._saved_at.get(name) == (table.limiter.inserts, table.limiter.samples,
                                                             len(table.fenced_writers)):
                continue
            try:
                self.checkpoint_table(table)
            except FencedError as err:
                return [*failed, f"{name}: {err}"]  # no table of this server may checkpoint now
            except Exception as err:  # noqa: BLE001 - any failure is reported; the loop must live on
                log.error("table %s: checkpoint failed: %s", name, err)
                failed.append(f"{name}: {type(err).__name__}: {err}")
        return failed

    def _checkpoint_loop(self) -> None:
        # A loop that died silently left writers waiting on durability for their whole timeout
        # (an hour) before anything was said: every failure is caught, counted and retried.
        while not self.stopping.wait(self.config.checkpoint_interval_s):
            try:
                self.checkpoint_all(only_changed=True)
            except Exception:  # noqa: BLE001
                log.exception("replay checkpoint loop: unexpected failure; retrying at the next interval")

    def wait(self, timeout: float | None = None) -> bool:
        return self.stopping.wait(timeout)

    def stop(self, grace: float = 5.0, checkpoint: bool = True) -> None:
        """Refuse new calls, end streams and waits (UNAVAILABLE: clients reconnect), let
        running requests finish, then checkpoint."""
        if self.stopping.is_set():
            return
        self.stopping.set()
        if self._health is not None:
            self._health.enter_graceful_shutdown()
        for table in self.tables.values():
            table.close()
        if self._grpc is not None:
            self._grpc.stop(grace).wait(grace + 1)
        if self._ticker is not None:
            self._ticker.join(timeout=60)
        if checkpoint and self.checkpointer is not None:
            self.final_checkpoint_errors = self.checkpoint_all(only_changed=True)
            if self.final_checkpoint_errors:
                log.error("replay stopped WITHOUT its final checkpoint: %s; what was acknowledged since the last "
                          "checkpoint is only in the writers' resend buffers", self.final_checkpoint_errors)
        self.metrics.stop()
