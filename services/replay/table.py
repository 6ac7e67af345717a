"""One replay table: preallocated numpy ring buffers per field, FIFO eviction, uniform
sampling, and the rate limiter, all behind one condition variable.

Keys are insert indices: the table holds keys [inserts - size, inserts), key k in slot
k % max_size. Data moves in and out only under the lock, so a sample can never see a
half-written sequence, and an insert is stored whole or not at all.
"""
from __future__ import annotations

import bisect
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
import threading
import time

import numpy as np

from services.replay.rate_limiter import RateLimiter
from services.replay.spec import TableSpec

_POLL_S = 0.2  # how often a blocked caller re-checks that its client is still there


def _take(buffers: Mapping[str, np.ndarray], slots: np.ndarray, _keys, _size) -> dict[str, np.ndarray]:
    return {name: np.take(buf, slots, axis=0) for name, buf in buffers.items()}


class WaitTimeout(Exception):
    """The rate limiter did not admit the call before its deadline."""


class Cancelled(Exception):
    """The client went away, or the table closed, while the call was waiting."""


class SpecMismatch(ValueError):
    pass


class WriterFenced(Exception):
    """A writer of an actor incarnation whose claims were given back (Info fence_writer_prefixes)."""


@dataclass
class Stats:
    inserted_bytes: int = 0
    sampled_bytes: int = 0
    insert_blocked_s: float = 0.0
    sample_blocked_s: float = 0.0
    checkpoints: int = 0
    last_checkpoint_path: str = ""


class NumberRanges:
    """A set of request numbers as sorted, disjoint [lo, hi] ranges: exact at any size, and
    small where numbers go missing together (a lost stream's requests are consecutive)."""

    def __init__(self, ranges: Iterable[Iterable[int]] = ()):
        self._r: list[list[int]] = sorted([int(lo), int(hi)] for lo, hi in ranges)

    def _find(self, n: int) -> int:
        i = bisect.bisect_right(self._r, [n, float("inf")]) - 1
        return i if i >= 0 and self._r[i][0] <= n <= self._r[i][1] else -1

    def __contains__(self, n: int) -> bool:
        return self._find(n) >= 0

    def add(self, n: int) -> None:
        if n in self:
            return
        i = bisect.bisect_left(self._r, [n, n])
        left = i > 0 and self._r[i - 1][1] == n - 1
        right = i < len(self._r) and self._r[i][0] == n + 1
        if left and right:
            self._r[i - 1][1] = self._r[i][1]
            del self._r[i]
        elif left:
            self._r[i - 1][1] = n
        elif right:
            self._r[i][0] = n
        else:
            self._r.insert(i, [n, n])

    def discard(self, n: int) -> None:
        i = self._find(n)
        if i < 0:
            return
        lo, hi = self._r[i]
        pieces = [p for p in ([lo, n - 1], [n + 1, hi]) if p[0] <= p[1]]
        self._r[i:i + 1] = pieces

    def __len__(self) -> int:
        return sum(hi - lo + 1 for lo, hi in self._r)

    def __bool__(self) -> bool:
        return bool(self._r)

    def __eq__(self, other) -> bool:
        return isinstance(other, NumberRanges) and self._r == other._r

    def __repr__(self) -> str:
        return f"NumberRanges({self._r})"

    def __iter__(self):
        for lo, hi in self._r:
            yield from range(lo, hi + 1)

    def to_json(self) -> list[list[int]]:
        return [list(r) for r in self._r]

    @classmethod
    def from_json(cls, data) -> "NumberRanges":
        """Pairs, or the plain numbers that checkpoints before the ranges held."""
        out = cls()
        for item in data:
            if isinstance(item, (list, tuple)):
                out._r.append([int(item[0]), int(item[1])])
            else:
                out.add(int(item))
        out._r.sort()
        return out


@dataclass
class WriterAccount:
    """What one writer's numbered requests did. Each number is stored at most once, so the
    numbers below `highest` that were never stored are exactly highest - requests: the
    gaps, sent (or acknowledged by a server that then crashed) and not stored."""
    floor: int = 0  # every number <= floor was stored (or given up on; see WriterLog)
    above: dict[int, int] = field(default_factory=dict)  # stored numbers > floor -> first key
    recent: OrderedDict[int, int] = field(default_factory=OrderedDict)  # newest stored -> first key
    given_up: NumberRanges = field(default_factory=NumberRanges)  # <= floor, never stored (all of them)
    highest: int = 0
    requests: int = 0
    sequences: int = 0

    @property
    def gaps(self) -> int:
        return self.highest - self.requests

    def to_json(self) -> dict:
        return {"floor": self.floor, "above": [[n, k] for n, k in self.above.items()],
                "recent": [[n, k] for n, k in self.recent.items()], "given_up": self.given_up.to_json(),
                "highest": self.highest, "requests": self.requests, "sequences": self.sequences}

    @classmethod
    def from_json(cls, data) -> "WriterAccount":
        if isinstance(data, list):  # v1 checkpoints: [last stored number, [[number, first key], ...]]
            last, recent = data
            return cls(floor=int(last), recent=OrderedDict((int(n), int(k)) for n, k in recent),
                       highest=int(last), requests=int(last))
        return cls(floor=int(data["floor"]), above={int(n): int(k) for n, k in data["above"]},
                   recent=OrderedDict((int(n), int(k)) for n, k in data["recent"]),
                   given_up=NumberRanges.from_json(data["given_up"]),
                   highest=int(data["highest"]), requests=int(data["requests"]), sequences=int(data["sequences"]))


class WriterLog:
    """Per writer, which of its numbered requests were stored: what makes resent inserts
    exactly-once, in any order. A number is a duplicate only if it was stored: every number
    up to a writer's `floor` was, and the stored ones above it are kept one by one, so
    requests that overtake each other (several streams, a resend after a reconnect) are
    all stored once. A gap that stays open while `window` later numbers are stored is given
    up on: the floor moves past it and the number is remembered as never stored, every one
    of them (as ranges), so a resend however late is stored, never answered "duplicate".

    No writer is forgotten (a forgotten writer's resend was stored twice and its account
    restarted, showing false gaps): a run whose actors restart often makes many writers, so
    beyond `active_writers` the least recently seen lose their `recent` first keys (a
    duplicate of theirs is answered with first key 0), which keeps an idle account to its
    floor, its few open numbers and its ranges."""

    def __init__(self, active_writers: int = 4096, window: int = 1024, recent: int = 64):
        self.active_writers, self.window, self.recent = active_writers, window, recent
        self._log: OrderedDict[str, WriterAccount] = OrderedDict()  # active, least recently seen first
        self._idle: dict[str, WriterAccount] = {}  # past active_writers: kept, without `recent`
        self._idle_gaps = 0  # their gaps, which do not change while they are idle

    def _get(self, writer: str) -> WriterAccount | None:
        account = self._log.get(writer)
        return account if account is not None else self._idle.get(writer)

    def seen(self, key: tuple[str, int] | None) -> int | None:
        """The earlier first key (0 if too old to remember) when `key` was stored, else None."""
        if not key or not key[0]:
            return None
        account = self._get(key[0])
        number = key[1]
        if account is None or number in account.given_up:
            return None
        if number in account.above:
            return account.above[number]
        if number <= account.floor:
            return account.recent.get(number, 0)
        return None

    def record(self, key: tuple[str, int] | None, first_key: int, count: int = 0) -> None:
        if not key or not key[0]:
            return
        writer, number = key
        account = self._log.pop(writer, None)
        if account is None:
            account = self._idle.pop(writer, None)
            if account is not None:
                self._idle_gaps -= account.gaps
        account = account or WriterAccount()
        self._log[writer] = account
        account.requests += 1
        account.sequences += count
        account.highest = max(account.highest, number)
        account.recent[number] = first_key
        while len(account.recent) > self.recent:
            account.recent.popitem(last=False)
        if number in account.given_up:  # given up on as lost, and stored after all
            account.given_up.discard(number)
        elif number > account.floor:
            account.above[number] = first_key
        self._advance(account)
        self._retire()

    def _retire(self) -> None:
        while len(self._log) > self.active_writers:
            old, idle = self._log.popitem(last=False)
            idle.recent.clear()
            self._idle[old] = idle
            self._idle_gaps += idle.gaps

    def _advance(self, account: WriterAccount) -> None:
        while True:
            while account.floor + 1 in account.above:
                account.floor += 1
                del account.above[account.floor]
            if len(account.above) <= self.window:
                return
            account.floor += 1  # the lowest gap: not in `above`, by the loop before
            account.given_up.add(account.floor)

    def floor(self, writer: str) -> int:
        account = self._get(writer)
        return 0 if account is None else account.floor

    def account(self, writer: str) -> WriterAccount | None:
        return self._get(writer)

    def accounts(self) -> dict[str, WriterAccount]:
        return {**self._idle, **self._log}

    @property
    def gaps(self) -> int:
        return self._idle_gaps + sum(a.gaps for a in self._log.values())

    def __len__(self) -> int:
        return len(self._log) + len(self._idle)

    def to_json(self) -> dict:
        """Idle writers first, then the active ones least recently seen first: the order
        from_json rebuilds the same split from."""
        return {w: a.to_json() for w, a in {**self._idle, **self._log}.items()}

    @classmethod
    def from_json(cls, data: Mapping) -> "WriterLog":
        out = cls()
        for writer, entry in data.items():
            out._log[writer] = WriterAccount.from_json(entry)
        out._retire()
        return out


class Table:
    def __init__(self, name: str, max_size: int, limiter: RateLimiter,
                 spec: TableSpec | None = None, seed: int | None = None):
        if max_size < 1:
            raise ValueError(f"table {name}: max_size must be >= 1, got {max_size}")
        if limiter.min_size > max_size:
            raise ValueError(f"table {name}: min_size {limiter.min_size} > max_size {max_size} could never sample")
        self.name, self.max_size, self.limiter = name, max_size, limiter
        self.spec: TableSpec | None = None
        self.size = 0
        self.stats = Stats()
        self._buffers: dict[str, np.ndarray] = {}
        self._rng = np.random.default_rng(seed)
        self._cond = threading.Condition()
        self._frozen = False
        self._closed = False
        # While a snapshot is written: (its first key, its size), and the rows inserts have
        # overwritten since, as they were (copy on write): slot -> {field: row}.
        self._snap: tuple[int, int] | None = None
        self._cow: dict[int, dict[str, np.ndarray]] = {}
        self._snapshotting = False
        # Calls inside _wait now, per op: what says from outside that a call is blocked
        # (tests wait on it instead of sleeping and hoping the call has got there).
        self.waiting = {"insert": 0, "sample": 0}
        self.writers = WriterLog()
        # Writer id prefixes that may store nothing more (an actor role's earlier incarnations).
        self.fenced_writers: set[str] = set()
        # Per writer, the floor of its numbers in the newest checkpoint on disk: what a
        # writer may stop keeping for a resend (services/replay/client.py).
        self.durable: dict[str, int] = {}
        if spec is not None:
            self._allocate(spec)

    # -- spec ----------------------------------------------------------------------
    def _allocate(self, spec: TableSpec) -> None:
        # Touch every page now: a table that does not fit in memory fails at start, not hours
        # later, and the first pass through the ring does not pay page faults under the lock.
        self._buffers = {}
        for f in spec.fields:
            buf = np.empty((self.max_size, *f.shape), f.np_dtype)
            buf.fill(0)
            self._buffers[f.name] = buf
        self.spec = spec

    def adopt_spec(self, spec: TableSpec, admit: Callable[[int], None] | None = None) -> TableSpec:
        """Set the spec of a table created without one; check it against an existing one.
        Under the lock, so two first inserts of different specs cannot both pass. admit(bytes)
        raises when the ring the spec needs does not fit the server's memory budget."""
        with self._cond:
            if self.spec is None:
                if admit is not None:
                    admit(self.max_size * spec.sequence_nbytes)
                self._allocate(spec)
            elif spec != self.spec:
                raise SpecMismatch(f"table {self.name}: spec {spec.to_dicts()} differs from the table's "
                                   f"{self.spec.to_dicts()}")
            return self.spec

    @property
    def first_key(self) -> int:
        return self.limiter.inserts - self.size

    # -- waiting -------------------------------------------------------------------
    def _wait(self, op: str, ready: Callable[[], bool], deadline: float | None,
              is_active: Callable[[], bool] | None) -> float:
        if ready():
            return 0.0
        start = time.monotonic()
        self.waiting[op] += 1
        try:
            while not ready():
                if self._closed or (is_active is not None and not is_active()):
                    raise Cancelled(f"table {self.name}: call ended while waiting for the rate limiter")
                step = _POLL_S
                if deadline is not None:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        raise WaitTimeout(self._blocked_reason())
                    step = min(step, remaining)
                self._cond.wait(step)
        finally:
            self.waiting[op] -= 1
        return time.monotonic() - start

    def _blocked_reason(self) -> str:
        lim = self.limiter
        return (f"table {self.name}: rate limiter did not admit the call before its deadline "
                f"(size {self.size}, min_size {lim.min_size}, cursor {lim.cursor:g} in "
                f"[{lim.min_diff:g}, {lim.max_diff:g}], checkpointing={self._frozen})")

    # -- data ----------------------------------------------------------------------
    def insert(self, arrays: Mapping[str, np.ndarray], count: int, deadline: float | None = None,
               is_active: Callable[[], bool] | None = None,
               idempotency: tuple[str, int] | None = None) -> tuple[int, int, float, bool]:
        """Store `count` validated sequences; returns (first_key, size, seconds blocked,
        duplicate). idempotency (writer id, sequence number): a request numbered at or below
        the writer's last stored one is not stored again (duplicate True, its earlier first
        key). Checked again after the wait, under the same lock as the write: a resend on a
        new stream can race the original still waiting on a dead one."""
        with self._cond:
            if self.spec is None:
                raise SpecMismatch(f"table {self.name} has no spec yet")
            self._check_fence(idempotency)
            earlier = self.writers.seen(idempotency)
            if earlier is not None:
                return earlier, self.size, 0.0, True
            waited = self._wait("insert", lambda: not self._frozen and self.limiter.can_insert(count, self.size),
                                deadline, is_active)
            self._check_fence(idempotency)  # fenced while it waited: its claims went back meanwhile
            earlier = self.writers.seen(idempotency)
            if earlier is not None:
                return earlier, self.size, waited, True
            first_key = self.limiter.inserts
            if self._snap is not None:
                self._copy_on_write(first_key, count)
            start = first_key % self.max_size
            skip = max(0, count - self.max_size)  # a batch larger than the table keeps its tail
            start = (start + skip) % self.max_size
            n_first = min(count - skip, self.max_size - start)
            for name, buf in self._buffers.items():
                a = arrays[name]
                buf[start:start + n_first] = a[skip:skip + n_first]
                if skip + n_first < count:
                    buf[:count - skip - n_first] = a[skip + n_first:]
            self.limiter.inserts += count
            self.size = min(self.max_size, self.size + count)
            self.stats.inserted_bytes += count * self.spec.sequence_nbytes
            self.stats.insert_blocked_s += waited
            self.writers.record(idempotency, first_key, count)
            self._cond.notify_all()
            return first_key, self.size, waited, False

    def sample(self, batch_size: int, deadline: float | None = None, is_active: Callable[[], bool] | None = None,
               gather: Callable | None = None) -> tuple[object, np.ndarray, int, float]:
        """Draw batch_size sequences uniformly; returns (gathered, keys, size, seconds blocked).
        gather(buffers, slots, keys, size) runs under the lock and copies the rows out (the
        server encodes them straight into a response); by default a dict of [B, ...] arrays."""
        with self._cond:
            waited = self._wait("sample", lambda: self.limiter.can_sample(batch_size, self.size), deadline, is_active)
            if self.size >= batch_size:
                positions = self._rng.choice(self.size, batch_size, replace=False)
            else:
                positions = self._rng.integers(0, self.size, batch_size)
            keys = self.first_key + positions.astype(np.int64)
            slots = keys % self.max_size
            out = (gather or _take)(self._buffers, slots, keys, self.size)
            self.limiter.samples += batch_size
            self.stats.sampled_bytes += batch_size * self.spec.sequence_nbytes
            self.stats.sample_blocked_s += waited
            self._cond.notify_all()
            return out, keys, self.size, waited

    def align_samples(self, consumed: int) -> int:
        """Set the rate limiter's sample count to what the sampler's state has used (a
        learner restored from a checkpoint: the batches it drew and never applied, in
        flight when it stopped or updates lost with a crash, would otherwise be gone from
        the run's budget). Returns the change (negative: sequences given back)."""
        if consumed < 0:
            raise ValueError(f"consumed must be >= 0, got {consumed}")
        with self._cond:
            change = consumed - self.limiter.samples
            self.limiter.samples = consumed
            self._cond.notify_all()
            return change

    def info(self) -> dict:
        with self._cond:
            return self._describe()

    def _describe(self) -> dict:
        lim = self.limiter
        return {
            "name": self.name, "max_size": self.max_size, "size": self.size,
            "inserts": lim.inserts, "samples": lim.samples, "first_key": self.first_key,
            "spec": self.spec, "rate_limiter": {**lim.config(), "cursor": lim.cursor,
                                                 "min_diff": lim.min_diff, "max_diff": lim.max_diff,
                                                 "insert_waiting": self.waiting["insert"],
                                                 "sample_waiting": self.waiting["sample"]},
            "stats": Stats(**vars(self.stats)),
            "writers": len(self.writers), "writer_gaps": self.writers.gaps,
        }

    # -- checkpoints ---------------------------------------------------------------
    def _copy_on_write(self, first_key: int, count: int) -> None:
        """Keep the rows of the snapshot that this insert is about to overwrite (the oldest,
        in a full table): the snapshot goes on reading them as they were."""
        snap_first, snap_size = self._snap
        old_keys = np.arange(first_key, first_key + count, dtype=np.int64) - self.max_size
        keep = old_keys[(old_keys >= snap_first) & (old_keys < snap_first + snap_size)]
        for slot in (keep % self.max_size).tolist():
            if slot not in self._cow:
                self._cow[slot] = {name: buf[slot].copy() for name, buf in self._buffers.items()}

    @contextmanager
    def snapshot(self) -> Iterator[tuple[dict, Callable[[str, int, int], np.ndarray]]]:
        """(state, read) of the table as of now, while inserts and samples go on: read(field,
        lo, hi) copies rows lo..hi (oldest first) of the snapshot out, under the lock for
        that copy only. Rows that inserts overwrite meanwhile are copied aside first (copy on
        write), so the snapshot stays one consistent state at the cost of the rows inserted
        while it is read, not of the table."""
        with self._cond:
            while self._snapshotting or self._frozen:
                self._cond.wait()
            self._snapshotting = True
            state = self._describe()
            state["rng"] = self._rng.bit_generator.state
            state["writers"] = self.writers.to_json()
            state["fenced_writers"] = sorted(self.fenced_writers)
            self._snap, self._cow = (self.first_key, self.size), {}
        first = state["first_key"]

        def read(name: str, lo: int, hi: int) -> np.ndarray:
            with self._cond:
                slots = (first + np.arange(lo, hi, dtype=np.int64)) % self.max_size
                rows = self._buffers[name][slots]  # a copy (fancy indexing)
                if self._cow:
                    for j, slot in enumerate(slots.tolist()):
                        saved = self._cow.get(slot)
                        if saved is not None:
                            rows[j] = saved[name]
                return rows

        try:
            yield state, read
        finally:
            with self._cond:
                self._snap, self._cow, self._snapshotting = None, {}, False
                self._cond.notify_all()

    @contextmanager
    def frozen(self) -> Iterator[tuple[dict, dict[str, list[np.ndarray]]]]:
        """Hold inserts off and yield (state, contents) as of now: contents per field as
        contiguous ring slices, oldest first. Samples go on (they only read the buffers);
        the state is the counters they had when the freeze began."""
        with self._cond:
            while self._frozen or self._snapshotting:
                self._cond.wait()
            self._frozen = True
            state = self._describe()
            state["rng"] = self._rng.bit_generator.state
            state["writers"] = self.writers.to_json()
            state["fenced_writers"] = sorted(self.fenced_writers)
            start = self.first_key % self.max_size
            head = min(self.size, self.max_size - start)
            views = {name: [buf[start:start + head], buf[:self.size - head]] for name, buf in self._buffers.items()}
        try:
            yield state, views
        finally:
            with self._cond:
                self._frozen = False
                self._cond.notify_all()

    def restore(self, state: Mapping, spec: TableSpec, arrays: Mapping[str, np.ndarray] | None = None,
                fill: Callable | None = None) -> None:
        """Load contents (oldest first) and counters saved by a checkpoint. A smaller
        max_size keeps the newest sequences. Either `arrays` (whole fields in memory) or
        fill(buffers, skip, slots): copy each field's saved rows skip.. into buffers[name][slots],
        streamed from the file, so the restore needs no second copy of the table. If fill
        raises, the table stays empty."""
        with self._cond:
            if self.limiter.inserts or self.size:
                raise RuntimeError(f"table {self.name}: restore into a table that already holds data")
            if self.spec is None:
                self._allocate(spec)
            elif spec != self.spec:
                raise SpecMismatch(f"table {self.name}: checkpoint spec {spec.to_dicts()} differs from "
                                   f"the configured {self.spec.to_dicts()}")
            saved = int(state["size"])
            inserts = int(state["inserts"])
            keep = min(saved, self.max_size)
            keys = np.arange(inserts - keep, inserts, dtype=np.int64)
            slots = keys % self.max_size
            if fill is not None:
                fill(self._buffers, saved - keep, slots)
            else:
                for name, buf in self._buffers.items():
                    buf[slots] = arrays[name][saved - keep:]
            self.size = keep
            self.limiter.inserts, self.limiter.samples = inserts, int(state["samples"])
            stats = state.get("stats", {})
            self.stats.inserted_bytes = int(stats.get("inserted_bytes", 0))
            self.stats.sampled_bytes = int(stats.get("sampled_bytes", 0))
            if "rng" in state:
                self._rng.bit_generator.state = state["rng"]
            self.writers = WriterLog.from_json(state.get("writers", {}))
            self.fenced_writers = set(state.get("fenced_writers", ()))
            self.durable = {w: a.floor for w, a in self.writers.accounts().items()}
            self._cond.notify_all()

    def mark_durable(self, writers: Mapping) -> None:
        """A checkpoint holding `writers` (its WriterLog.to_json) is on disk."""
        floors = {w: WriterAccount.from_json(entry).floor for w, entry in writers.items()}
        with self._cond:
            for w, floor in floors.items():
                self.durable[w] = max(floor, self.durable.get(w, 0))

    # Readers of the writer log from other threads take the table's lock: inserts change it.
    def writer_gaps(self) -> int:
        with self._cond:
            return self.writers.gaps

    @staticmethod
    def _counts(a: WriterAccount) -> dict[str, int]:
        return {"requests": a.requests, "sequences": a.sequences, "highest": a.highest, "floor": a.floor,
                "gaps": a.gaps}

    def writer_account(self, writer: str) -> dict[str, int] | None:
        with self._cond:
            account = self.writers.account(writer)
            return None if account is None else self._counts(account)

    def writer_accounts(self) -> dict[str, dict[str, int]]:
        with self._cond:
            return {w: self._counts(a) for w, a in self.writers.accounts().items()}

    def prefix_sequences(self, prefix: str, fence: Iterable[str] = ()) -> int:
        """Sequences stored from writers whose id starts with prefix; fence first (under the
        same lock): writers starting with any of those store nothing after this count."""
        with self._cond:
            self.fenced_writers.update(p for p in fence if p)
            return sum(a.sequences for w, a in self.writers.accounts().items() if w.startswith(prefix))

    def _check_fence(self, key: tuple[str, int] | None) -> None:
        if key and key[0] and self.fenced_writers and any(key[0].startswith(p) for p in self.fenced_writers):
            raise WriterFenced(f"table {self.name}: writer {key[0]} is fenced: its role restarted and gave back "
                               "what it had not stored, which the new incarnation runs again")

    def durable_number(self, writer: str, persistent: bool) -> int:
        """The writer's numbers up to this one need no resend: in a checkpoint on disk, or,
        for a server that keeps none (a restart loses the table anyway), stored."""
        with self._cond:
            return self.durable.get(writer, 0) if persistent else self.writers.floor(writer)

    def close(self) -> None:
        """Wake every waiting caller so the server can shut down."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
