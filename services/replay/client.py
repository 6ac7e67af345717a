"""Client of the replay service for actors, learners and tools.

    with ReplayClient("127.0.0.1:50051") as replay:
        with replay.writer() as w:             # actors: streamed, acknowledged, bounded
            w.append(sequence)                 # dict[str, np.ndarray], one sequence
        for batch in replay.sample(128):       # learner: prefetched dicts of [B, ...] arrays
            ...

Every unary call has a deadline and is retried with backoff on UNAVAILABLE. Streams are
long-lived, so instead of a call deadline each request carries the time it may wait for
the server's rate limiter (DEADLINE_EXCEEDED past it), keepalive pings detect a dead
peer, and the waits on this side (flush, next batch) have timeouts of their own.

Inserts are numbered (a writer id and 1, 2, 3, ...), so a request resent after a lost
acknowledgement, or after a replay restart, is stored once; see ReplayWriter for what a
writer keeps to resend and docs/replay.md for the guarantee.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Iterator, Mapping, Sequence
import dataclasses
from dataclasses import dataclass
import logging
import math
import queue
import threading
import time
import uuid

import grpc
import numpy as np

from services.proto_gen.decadqn.v1 import replay_pb2, replay_pb2_grpc
from services.replay.messages import DEFAULT_TABLE, SERVICE_NAME, decode_sample, encode_insert
from services.replay.spec import TableSpec
from services.rpc import grpc_common

log = logging.getLogger(__name__)

Batch = dict[str, np.ndarray]
_END = object()
# Extra time a waiting client allows beyond the server's own rate-limiter timeout, so the
# server's DEADLINE_EXCEEDED (with its explanation) arrives first; generous, because on a
# loaded machine that answer can take seconds to be scheduled (5 s was seen to be short).
_MARGIN_S = 30.0


def stack(sequences: Sequence[Mapping[str, np.ndarray]]) -> Batch:
    """Stack per-sequence dicts into one dict of [K, ...] arrays."""
    if not sequences:
        raise ValueError("no sequences to stack")
    names = sequences[0].keys()
    return {name: np.stack([np.asarray(s[name]) for s in sequences]) for name in names}


def _as_batch(batch: Mapping[str, np.ndarray] | Sequence[Mapping[str, np.ndarray]]) -> Batch:
    return dict(batch) if isinstance(batch, Mapping) else stack(batch)


def _count(batch: Batch) -> int:
    return len(next(iter(batch.values())))


def _ms(seconds: float | None) -> int:
    """A wait in seconds as the requests carry it: 0 = no limit of its own."""
    return 0 if seconds is None or math.isinf(seconds) else max(1, int(seconds * 1000))


# Runs of requests forgotten as durable (an actor's requests are one size: a run is one
# entry), to count exactly what a server start that lost its checkpoints lost.
_FORGOTTEN_KEPT = 4096


class Forgotten:
    """(first number, last number, sequences each) runs of the requests a writer dropped as
    durable, in increasing number order; at most `keep` runs (the oldest go first, and a
    count reaching past them says "at least")."""

    def __init__(self, keep: int = _FORGOTTEN_KEPT):
        self.runs: deque[list[int]] = deque()
        self.keep, self.dropped = keep, False

    def add(self, number: int, count: int) -> None:
        last = self.runs[-1] if self.runs else None
        if last is not None and last[1] + 1 == number and last[2] == count:
            last[1] = number
            return
        self.runs.append([number, number, count])
        if len(self.runs) > self.keep:
            self.runs.popleft()
            self.dropped = True

    def take_above(self, number: int) -> tuple[int, int, bool]:
        """Remove every request numbered above `number`: (requests, sequences, exact)."""
        requests = sequences = 0
        while self.runs and self.runs[-1][1] > number:
            first, last, count = self.runs[-1]
            lo = max(first, number + 1)
            requests += last - lo + 1
            sequences += (last - lo + 1) * count
            if lo == first:
                self.runs.pop()
            else:
                self.runs[-1][1] = number
        exact = not (self.dropped and (not self.runs or self.runs[0][0] > number + 1))
        return requests, sequences, exact

    def copy(self) -> "Forgotten":
        out = Forgotten(self.keep)
        out.runs, out.dropped = deque([list(r) for r in self.runs]), self.dropped
        return out


class ReplayClient(grpc_common.ChannelClient):
    def __init__(
        self,
        target: str,
        *,
        table: str = DEFAULT_TABLE,
        token: str | None = None,
        token_file: str | None = None,
        root_cert: str | bytes | None = None,
        server_name: str | None = None,
        timeout: float = 30.0,
        retries: int = 8,
        max_message_bytes: int = grpc_common.DEFAULT_MAX_MESSAGE_BYTES,
    ):
        """target "host:port". token: bearer token (else token_file, else $DECADQN_TOKEN).
        root_cert: PEM (path or bytes) of the server's CA, enabling TLS. timeout: default
        deadline of unary calls and the default rate-limiter wait of inserts and samples."""
        super().__init__(target, token=token, token_file=token_file, root_cert=root_cert, server_name=server_name,
                         timeout=timeout, max_message_bytes=max_message_bytes)
        self.table, self.retries = table, retries
        self._numbering = _Numbering()
        self._stub = replay_pb2_grpc.ReplayServiceStub(self._channel)
        # The bulk RPCs bypass the generated classes (see messages.py); same wire bytes.
        self._insert = self._channel.stream_stream(
            f"/{SERVICE_NAME}/Insert", response_deserializer=replay_pb2.InsertResponse.FromString)
        self._sample = self._channel.unary_stream(
            f"/{SERVICE_NAME}/Sample", request_serializer=replay_pb2.SampleRequest.SerializeToString,
            response_deserializer=decode_sample)

    def _retry(self, call):
        return grpc_common.with_retries(call, attempts=self.retries)

    # -- unary ---------------------------------------------------------------------
    def info(self, table: str | None = None, timeout: float | None = None,
             writer_id: str = "", writer_prefix: str = "", retry: bool = True,
             fence_writer_prefixes: Sequence[str] = ()) -> replay_pb2.TableInfo:
        """Size, counters, spec and rate-limiter state of one table (and of one writer's
        requests, given its id; of the sequences stored from writers whose id starts with
        writer_prefix). fence_writer_prefixes: writers whose id starts with any of them store
        nothing from now on (counted after the fence). retry=False: one attempt (a caller
        with a backoff of its own)."""
        request = replay_pb2.InfoRequest(table=table or self.table, writer_id=writer_id, writer_prefix=writer_prefix,
                                         fence_writer_prefixes=list(fence_writer_prefixes))
        call = lambda: self._stub.Info(request, timeout=timeout or self.timeout)
        return (self._retry(call) if retry else call()).tables[0]

    def spec(self, table: str | None = None, timeout: float | None = None) -> TableSpec | None:
        info = self.info(table, timeout)
        return TableSpec.from_proto(info.spec) if info.spec.fields else None

    def checkpoint(self, table: str | None = None, timeout: float | None = None) -> replay_pb2.TableInfo:
        """Write a checkpoint now; returns the counters it holds and its path
        (last_checkpoint_path)."""
        request = replay_pb2.CheckpointRequest(table=table or self.table)
        response = self._retry(lambda: self._stub.Checkpoint(request, timeout=timeout or self.timeout * 4))
        return response.tables[0]

    def insert(self, batch: Mapping[str, np.ndarray] | Sequence[Mapping[str, np.ndarray]], *,
               spec: TableSpec | None = None, table: str | None = None,
               timeout: float | None = None) -> np.ndarray:
        """Store K sequences (a dict of [K, ...] arrays, or a list of per-sequence dicts)
        all-or-nothing; returns their keys."""
        timeout = timeout or self.timeout
        # Retries resend the same numbered request: stored once even when an ack was lost.
        request = make_insert_request(_as_batch(batch), table or self.table, spec, timeout, self._numbering.next())

        def call():
            (ack,) = list(self._insert(iter([request]), timeout=timeout + _MARGIN_S))
            return np.arange(ack.first_key, ack.first_key + ack.count, dtype=np.int64)

        return self._retry(call)

    # -- streams -------------------------------------------------------------------
    def writer(self, *, batch_sequences: int = 16, max_in_flight_bytes: int = 64 << 20,
               max_unconfirmed_bytes: int = 256 << 20, spec: TableSpec | None = None, table: str | None = None,
               timeout: float | None = None, resume: "WriterState | None" = None,
               id_prefix: str = "") -> "ReplayWriter":
        """A streaming writer; see ReplayWriter. resume: what an earlier writer's detach()
        returned, to carry on as that writer. id_prefix: the start of its writer id (random
        after it), so that Info(writer_prefix=...) counts a group of writers."""
        return ReplayWriter(self, table or self.table, batch_sequences, max_in_flight_bytes, spec,
                            timeout or self.timeout, max_unconfirmed_bytes, resume, id_prefix)

    def sample(self, batch_size: int, *, num_batches: int | None = None, prefetch: int = 2,
               table: str | None = None, timeout: float | None = None, with_keys: bool = False,
               reopen: bool = True, expect_server_id: str = "") -> "SampleIterator":
        """Iterate over batches (dicts of read-only [B, ...] arrays) fetched ahead by a
        background thread. num_batches None: until close(). timeout: how long one batch may
        wait for the rate limiter (default: the client's timeout; math.inf: forever, e.g. a
        learner waiting for min_size). with_keys adds "_key" [B] int64 (field names cannot
        start with "_"). reopen False: an UNAVAILABLE stream is raised, not reopened, for a
        caller that must meet every new server itself (a restarted replay's rate limiter);
        expect_server_id: the server start it met (Info's server_id): another one answers
        ABORTED, raised by next()."""
        return SampleIterator(self, table or self.table, batch_size, num_batches, prefetch,
                              timeout or self.timeout, with_keys, reopen, expect_server_id)

    def sample_batch(self, batch_size: int, *, table: str | None = None, timeout: float | None = None,
                     with_keys: bool = False) -> Batch:
        """One batch, synchronously."""
        with self.sample(batch_size, num_batches=1, prefetch=1, table=table, timeout=timeout,
                         with_keys=with_keys) as it:
            return next(it)


def make_insert_request(batch: Batch, table: str, spec: TableSpec | None, timeout: float | None,
                        idempotency: tuple[str, int] = ("", 0)) -> bytes:
    """An encoded InsertRequest (one copy of the arrays, into the message bytes). Its
    idempotency key (writer id, number) travels with every resend of these bytes."""
    return encode_insert(table, batch, None if spec is None else spec.to_proto(), _ms(timeout), *idempotency)


class _Numbering:
    """A writer id and its request numbers 1, 2, 3, ...: the idempotency keys of one writer."""

    def __init__(self, prefix: str = ""):
        self.writer_id = prefix + uuid.uuid4().hex
        self._last = 0
        self._lock = threading.Lock()

    def next(self) -> tuple[str, int]:
        with self._lock:
            self._last += 1
            return self.writer_id, self._last

    def release(self, number: int) -> None:
        """Take back the newest number, never sent (its send failed before it was queued): a
        number skipped would read as a request lost (a gap) to the server."""
        with self._lock:
            if number == self._last:
                self._last -= 1


@dataclass(eq=False)
class _Request:
    number: int
    data: bytes  # the encoded request, resent as it is
    count: int
    size: int
    acked: bool = False


@dataclass
class WriterState:
    """What a writer hands over to its successor on another connection (ReplayWriter.detach):
    its id and numbering, what was never acknowledged, and what was acknowledged but is in
    no checkpoint yet, so a new stream to a replay found again resends both, exactly once."""
    numbering: _Numbering
    pending: list[_Request]
    unconfirmed: list[_Request]
    server_id: str
    acked_sequences: int
    duplicates: int
    resent_requests: int
    # The highest number any server start said was in its checkpoints, and what the writer
    # forgot as durable (number, sequences) since: a later start that holds less lost it.
    durable_seen: int = 0
    forgotten: "Forgotten" = dataclasses.field(default_factory=lambda: Forgotten())
    lost_sequences: int = 0
    lost_requests: int = 0


class ReplayWriter:
    """Streams inserts over one long-lived call, each request acknowledged by the server.

    append() buffers single sequences into requests of batch_sequences; append_batch()
    sends a stacked batch as one request. Requests sent but not yet acknowledged are
    bounded by max_in_flight_bytes: append blocks (backpressure) until acks free room, or
    raises TimeoutError after `timeout`.

    Durable acknowledgements: an ack says the request is in the server's memory; the server
    also says up to which number this writer's requests are in a checkpoint on disk. The
    writer keeps the acknowledged requests above that (at most max_unconfirmed_bytes;
    append blocks beyond, asking the server now and then how far its checkpoints got), and
    when it reconnects to a different server start (a replay restored from its checkpoint)
    it resends them before anything new. The server's dedupe makes every resend
    exactly-once. max_unconfirmed_bytes=0 keeps nothing: acknowledged is then only "in
    memory", as before.

    If the connection drops (UNAVAILABLE) the writer reconnects with backoff and resends
    what was not acknowledged. Any other error (e.g. INVALID_ARGUMENT for a malformed
    sequence) ends the stream and is raised, as a grpc.RpcError, by the next
    append/flush/close. detach() ends this writer and returns what it holds, for a writer
    on a new client (a replay that moved: ReplayClient.writer(resume=...)).
    """

    def __init__(self, client: ReplayClient, table: str, batch_sequences: int, max_in_flight_bytes: int,
                 spec: TableSpec | None, timeout: float, max_unconfirmed_bytes: int = 256 << 20,
                 resume: WriterState | None = None, id_prefix: str = ""):
        if batch_sequences < 1:
            raise ValueError("batch_sequences must be >= 1")
        if max_unconfirmed_bytes < 0:
            raise ValueError("max_unconfirmed_bytes must be >= 0")
        self._client, self.table, self.batch_sequences = client, table, batch_sequences
        self.max_in_flight_bytes, self.timeout = max_in_flight_bytes, timeout
        self.max_unconfirmed_bytes = max_unconfirmed_bytes
        self._spec = spec  # sent once with the first request, so a spec-less table adopts it
        self._buffer: list[Mapping[str, np.ndarray]] = []
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()  # a number is taken in the order requests are queued
        self._error: BaseException | None = None
        self._closed = False
        self._detached = False
        self._server_id = ""  # the server start the unconfirmed requests are stored in
        # (first_key, count) of the newest acknowledged requests; bounded, a writer lives for the run
        self.acked_keys: deque[tuple[int, int]] = deque(maxlen=1024)
        state = resume or WriterState(_Numbering(id_prefix), [], [], "", 0, 0, 0)
        self._numbering = state.numbering  # resends after a reconnect are stored once
        self._pending: deque[_Request] = deque(state.pending)  # sent, not acknowledged, in number order
        self._unconfirmed: deque[_Request] = deque(state.unconfirmed)  # acknowledged, not yet durable
        self._in_flight = sum(r.size for r in self._pending)
        self._unconfirmed_bytes = sum(r.size for r in self._unconfirmed)
        self._server_id = state.server_id
        self.acked_sequences = state.acked_sequences
        self.duplicates = state.duplicates  # sequences of acks of resends the server had already stored
        self.resent_requests = state.resent_requests  # acknowledged requests sent again to a restarted server
        self._durable_seen, self._forgotten = state.durable_seen, state.forgotten.copy()
        # Acknowledged as durable by an earlier server start, not held by a later one (its
        # checkpoint directory lost, or its newest checkpoint set aside as corrupt).
        self.lost_sequences, self.lost_requests = state.lost_sequences, state.lost_requests
        self.checkpoint_error = ""  # the replay's, as its Info last said (a durability wait asks)
        self._queue: queue.Queue = queue.Queue()
        self._call = None
        self._thread = threading.Thread(target=self._run, name="replay-writer", daemon=True)
        self._thread.start()

    @property
    def writer_id(self) -> str:
        return self._numbering.writer_id

    # -- caller side ---------------------------------------------------------------
    def append(self, sequence: Mapping[str, np.ndarray]) -> None:
        self._buffer.append(sequence)
        if len(self._buffer) >= self.batch_sequences:
            self._send_buffer()

    def append_batch(self, batch: Mapping[str, np.ndarray]) -> None:
        self._send(dict(batch))

    def _send_buffer(self) -> None:
        if self._buffer:
            batch, self._buffer = stack(self._buffer), []
            self._send(batch)

    def _send(self, batch: Batch) -> None:
        with self._send_lock:
            key = self._numbering.next()
            request = make_insert_request(batch, self.table, self._spec, self.timeout, key)
            self._spec = None
            item = _Request(key[1], request, _count(batch), len(request))
            try:
                self._queue_when_room(item)
            except BaseException:
                self._numbering.release(item.number)
                raise

    def _queue_when_room(self, item: _Request) -> None:
        """Queue `item` once the in-flight and unconfirmed bounds admit it (the send lock held)."""
        deadline = time.monotonic() + self.timeout + _MARGIN_S
        asked = time.monotonic()
        while True:
            with self._cond:
                self._raise_if_failed()
                full = self._in_flight and self._in_flight + item.size > self.max_in_flight_bytes
                kept = (self._unconfirmed_bytes and self.max_unconfirmed_bytes
                        and self._unconfirmed_bytes + item.size > self.max_unconfirmed_bytes)
                if not full and not kept:
                    self._pending.append(item)
                    self._in_flight += item.size
                    self._queue.put(item.data)
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    what = (f"{self._in_flight} bytes unacknowledged" if full else
                            f"{self._unconfirmed_bytes} bytes acknowledged but in no checkpoint yet "
                            "(max_unconfirmed_bytes; the replay's checkpoint interval sets how long they stay"
                            + (f"; its checkpoints fail: {self.checkpoint_error}" if self.checkpoint_error else "")
                            + ")")
                    raise TimeoutError(f"replay writer: {what} for {self.timeout}s")
                if not (kept and time.monotonic() - asked > 0.5):
                    self._cond.wait(min(remaining, 0.5))
                    continue
            asked = time.monotonic()
            self._ask_durable()

    def _ask_durable(self) -> None:
        """Held back by unconfirmed requests: ask how far the server's checkpoints got (the
        acks that would say so come only with new requests)."""
        try:
            info = self._client.info(self.table, timeout=min(self.timeout, 10.0), writer_id=self.writer_id,
                                     retry=False)
        except grpc.RpcError:
            return  # the stream's own reconnect deals with a lost server
        if info.checkpoint_error and info.checkpoint_error != self.checkpoint_error:
            # Said at once: the wait for durability will not end while checkpoints fail.
            log.warning("replay writer %s: waiting on durability, but the replay's checkpoints fail (%d so far): "
                        "%s", self.writer_id, info.checkpoint_failures, info.checkpoint_error)
        self.checkpoint_error = info.checkpoint_error
        with self._cond:
            if info.server_id == self._server_id:
                self._trim(info.writer.durable_number)
            self._cond.notify_all()

    def _trim(self, durable: int) -> None:
        if not self.max_unconfirmed_bytes:
            return
        self._durable_seen = max(self._durable_seen, durable)
        while self._unconfirmed and self._unconfirmed[0].number <= durable:
            item = self._unconfirmed.popleft()
            self._unconfirmed_bytes -= item.size
            self._forgotten.add(item.number, item.count)

    def _check_durable(self, server_durable: int) -> None:
        """A new server start holds this writer's requests up to server_durable; an earlier
        one said up to _durable_seen were in its checkpoints, and those were forgotten: any
        between the two are gone for good. Said at once, and counted exactly."""
        if not self.max_unconfirmed_bytes or server_durable >= self._durable_seen:
            return
        requests, sequences, kept_all = self._forgotten.take_above(server_durable)
        self.lost_requests += requests
        self.lost_sequences += sequences
        log.error("replay writer %s: the replay (a new start) holds this writer's requests up to number %d, but an "
                  "earlier start said numbers up to %d were in its checkpoints: %d requests (%s%d sequences) the "
                  "writer no longer has are lost. Its checkpoint directory was lost or replaced, or its newest "
                  "checkpoint was set aside as corrupt", self.writer_id, server_durable, self._durable_seen,
                  requests, "" if kept_all else "at least ", sequences)
        self._durable_seen = server_durable

    def flush(self, timeout: float | None = None) -> None:
        """Send buffered sequences and wait until everything sent is acknowledged."""
        self._send_buffer()
        deadline = time.monotonic() + (timeout or self.timeout + _MARGIN_S)
        with self._cond:
            while self._pending and self._error is None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"replay writer: {len(self._pending)} requests unacknowledged")
                self._cond.wait(remaining)
            self._raise_if_failed()

    def close(self, timeout: float | None = None) -> None:
        """Flush, then end the stream."""
        if self._closed:
            return
        try:
            self.flush(timeout)
        finally:
            self._end()
            self._thread.join(timeout=self.timeout)
            if self._call is not None and self._thread.is_alive():
                self._call.cancel()

    def detach(self) -> WriterState:
        """End this writer's stream without waiting for acks and return what it holds (its
        numbering, the unacknowledged and the not yet durable requests), for
        ReplayClient.writer(resume=...). Sequences buffered by append() go with it, sent."""
        if self._buffer and self._error is None:
            try:
                self._send_buffer()
            except (grpc.RpcError, RuntimeError, TimeoutError):
                pass
        with self._cond:
            self._detached = True
        self._end()
        if self._call is not None:
            self._call.cancel()
        self._thread.join(timeout=self.timeout)
        with self._cond:
            return WriterState(self._numbering, list(self._pending), list(self._unconfirmed), self._server_id,
                               self.acked_sequences, self.duplicates, self.resent_requests, self._durable_seen,
                               self._forgotten.copy(), self.lost_sequences, self.lost_requests)

    def __enter__(self) -> "ReplayWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:  # don't block on acks while an exception is already on its way
            self._end()
            if self._call is not None:
                self._call.cancel()

    def _end(self) -> None:
        with self._cond:  # under the lock, so a reconnect cannot swap the queue in between
            self._closed = True
            self._queue.put(_END)

    @property
    def failed(self) -> bool:
        """The stream ended with an error (its reconnects spent): detach() and resume elsewhere."""
        with self._cond:
            return self._error is not None

    @property
    def in_flight_bytes(self) -> int:
        with self._cond:
            return self._in_flight

    @property
    def unconfirmed_bytes(self) -> int:
        """Acknowledged, kept for a resend until the server's checkpoint holds them."""
        with self._cond:
            return self._unconfirmed_bytes

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise self._error

    # -- background: one call at a time, reopened on UNAVAILABLE -------------------
    def _requests(self, q: queue.Queue):
        while True:
            item = q.get()
            if item is _END:
                return
            yield item

    def _meet_server(self) -> None:
        """Before each call: which server start answers? A new one (a replay restored from
        its checkpoint) lacks what it acknowledged after that checkpoint: those requests
        go again, first."""
        # One attempt: the stream's own backoff retries, and once that gives up the caller
        # (an actor) resolves the replay's address again. Retries nested in each attempt
        # kept a writer on a dead address for minutes.
        info = self._client.info(self.table, writer_id=self.writer_id, retry=False)
        with self._cond:
            if self._server_id and info.server_id != self._server_id:
                durable = info.writer.durable_number
                self._check_durable(durable)
                if self.max_unconfirmed_bytes:
                    # What the new start holds already is forgotten as durable, as an ack would.
                    for r in self._unconfirmed:
                        if r.number <= durable:
                            self._forgotten.add(r.number, r.count)
                    self._durable_seen = max(self._durable_seen, durable)
                again = [r for r in self._unconfirmed if r.number > durable]
                log.info("replay writer %s: a new replay server; resending %d acknowledged requests%s its "
                         "checkpoint does not hold", self.writer_id, len(again),
                         f" (numbers {again[0].number}..{again[-1].number})" if again else "")
                self.resent_requests += len(again)
                self._unconfirmed.clear()
                self._unconfirmed_bytes = 0
                self._pending = deque(sorted([*again, *self._pending], key=lambda r: r.number))
                self._in_flight = sum(r.size for r in self._pending)
            elif info.server_id == self._server_id:
                self._trim(info.writer.durable_number)
            self._server_id = info.server_id

    def _on_ack(self, ack) -> bool:
        """Book one ack (under the lock); False when it came from another server start
        than the one met before the call (a restart between the two): reconnect."""
        item = self._pending.popleft()
        self._in_flight -= item.size
        if not item.acked:
            item.acked = True
            self.acked_sequences += item.count
            self.acked_keys.append((ack.first_key, ack.count))
        self.duplicates += ack.count if ack.duplicate else 0
        self._trim(ack.durable_number)  # first: what it forgets is older than this request
        if self.max_unconfirmed_bytes and item.number > ack.durable_number:
            self._unconfirmed.append(item)
            self._unconfirmed_bytes += item.size
        elif self.max_unconfirmed_bytes:
            self._forgotten.add(item.number, item.count)  # durable as it was acknowledged
        self._cond.notify_all()
        return not ack.server_id or ack.server_id == self._server_id

    def _run(self) -> None:
        delays = None
        while True:
            try:
                with self._cond:
                    if self._closed and (not self._pending or self._detached):
                        return
                self._meet_server()
                with self._cond:
                    if self._detached:
                        return
                    # A fresh queue per call: the old call's request iterator may still hold
                    # the previous one; unacknowledged requests go first, in order.
                    q = queue.Queue()
                    for item in self._pending:
                        q.put(item.data)
                    old, self._queue = self._queue, q
                    if self._closed:
                        q.put(_END)
                old.put(_END)
                # Requests queued on the old queue after the copy were also appended to
                # _pending under the lock, so they are already in q.
                self._call = self._client._insert(self._requests(q))
                moved = False
                for ack in self._call:
                    with self._cond:
                        moved = not self._on_ack(ack)
                    delays = None
                    if moved:
                        self._call.cancel()
                        break
                if moved:
                    continue
                with self._cond:  # the call ended after our _END
                    if self._pending and not self._detached:
                        self._error = RuntimeError(f"replay writer: stream ended with {len(self._pending)} "
                                                   "requests unacknowledged")
                    self._cond.notify_all()
                return
            except grpc.RpcError as err:
                if err.code() == grpc.StatusCode.CANCELLED and (self._closed or self._detached):
                    return
                if grpc_common.is_retryable(err):
                    delays = delays or iter(grpc_common.backoff_delays(self._client.retries))
                    delay = next(delays, None)
                    if delay is not None:
                        log.info("replay writer: %s, reconnecting in %.2fs", err.code().name, delay)
                        time.sleep(delay)
                        continue
                with self._cond:
                    self._error = err
                    self._cond.notify_all()
                return


class SampleIterator:
    """Batches from one Sample stream, fetched ahead into a bounded queue by a background
    thread (at most `prefetch` batches wait decoded; the server draws a batch only when
    the stream has room, so prefetching takes little from the rate limiter). Reopens the
    stream on UNAVAILABLE; any other error is raised by next()."""

    def __init__(self, client: ReplayClient, table: str, batch_size: int, num_batches: int | None,
                 prefetch: int, timeout: float, with_keys: bool, reopen: bool = True, expect_server_id: str = ""):
        if batch_size < 1 or prefetch < 1:
            raise ValueError("batch_size and prefetch must be >= 1")
        self._client, self.table, self.batch_size = client, table, batch_size
        self._remaining = num_batches
        self.timeout, self._with_keys, self._reopen = timeout, with_keys, reopen
        self._expect_server_id = expect_server_id
        self._queue: queue.Queue = queue.Queue(maxsize=prefetch)
        self._closed = threading.Event()
        self._call = None
        self._finished = False
        self._thread = threading.Thread(target=self._run, name="replay-sampler", daemon=True)
        self._thread.start()

    def __iter__(self) -> Iterator[Batch]:
        return self

    def __next__(self) -> Batch:
        if self._finished:
            raise StopIteration
        wait = None if math.isinf(self.timeout) else self.timeout + _MARGIN_S
        deadline = None if wait is None else time.monotonic() + wait
        while True:
            # In short steps, so that close() from another thread ends a wait without limit
            # (a learner stopping while no data comes) instead of leaving it blocked forever.
            try:
                item = self._queue.get(timeout=0.2)
                break
            except queue.Empty:
                if self._closed.is_set():
                    self._finished = True
                    raise StopIteration from None
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"replay sampler: no batch within {wait}s") from None
        if item is _END:
            self._finished = True
            raise StopIteration
        if isinstance(item, BaseException):
            self._finished = True
            raise item
        return item

    def close(self) -> None:
        self._closed.set()
        if self._call is not None:
            self._call.cancel()
        self._thread.join(timeout=5)

    def __enter__(self) -> "SampleIterator":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _put(self, item) -> bool:
        while not self._closed.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        delays = None
        while not self._closed.is_set():
            if self._remaining == 0:  # the stream broke after its last batch arrived
                self._put(_END)
                return
            request = replay_pb2.SampleRequest(table=self.table, batch_size=self.batch_size,
                                               num_batches=self._remaining or 0, timeout_ms=_ms(self.timeout),
                                               expect_server_id=self._expect_server_id)
            try:
                self._call = self._client._sample(request)
                if self._closed.is_set():
                    self._call.cancel()
                for batch, keys, _size in self._call:
                    if self._with_keys:
                        batch["_key"] = keys
                    if not self._put(batch):
                        return
                    delays = None
                    if self._remaining is not None:
                        self._remaining -= 1
                self._put(_END)
                return
            except grpc.RpcError as err:
                if self._closed.is_set():
                    return
                if self._reopen and grpc_common.is_retryable(err):
                    delays = delays or iter(grpc_common.backoff_delays(self._client.retries))
                    delay = next(delays, None)
                    if delay is not None:
                        log.info("replay sampler: %s, reconnecting in %.2fs", err.code().name, delay)
                        time.sleep(delay)
                        continue
                self._put(err)
                return
