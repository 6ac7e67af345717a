"""Prometheus metrics of one replay server, in a registry of its own (several servers can
share a process, e.g. in tests). Names follow Prometheus conventions: decadqn_replay_
prefix, base units (seconds, bytes), _total on counters; the only labels are the table
name, the operation and a fixed set of rejection reasons."""
from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

# From 50 us (a small insert on loopback) to 10 s (a caller held by the rate limiter).
LATENCY_BUCKETS = (5e-5, 1e-4, 2.5e-4, 5e-4, 7.5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2,
                   0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class ReplayMetrics:
    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry or CollectorRegistry()
        r, p = self.registry, "decadqn_replay_"
        self.size = Gauge(p + "size", "Sequences stored.", ["table"], registry=r)
        self.max_size = Gauge(p + "max_size", "Capacity in sequences.", ["table"], registry=r)
        self.inserted = Counter(p + "inserted_sequences", "Sequences inserted.", ["table"], registry=r)
        self.duplicates = Counter(p + "duplicate_sequences",
                                  "Sequences of resent inserts recognised by their idempotency key, not stored again.",
                                  ["table"], registry=r)
        self.writer_gaps = Gauge(p + "writer_gaps",
                                 "Numbered requests below their writer's newest stored one that were never stored: "
                                 "lost unless the writer resends them.", ["table"], registry=r)
        self.sampled = Counter(p + "sampled_sequences", "Sequences sampled.", ["table"], registry=r)
        self.inserted_bytes = Counter(p + "inserted_bytes", "Payload bytes inserted.", ["table"], registry=r)
        self.sampled_bytes = Counter(p + "sampled_bytes", "Payload bytes sampled.", ["table"], registry=r)
        self.insert_latency = Histogram(p + "insert_latency_seconds",
                                        "Time to validate and store one insert request, rate-limiter wait included.",
                                        ["table"], buckets=LATENCY_BUCKETS, registry=r)
        self.sample_latency = Histogram(p + "sample_latency_seconds",
                                        "Time to draw and encode one batch, rate-limiter wait included.",
                                        ["table"], buckets=LATENCY_BUCKETS, registry=r)
        self.rejected = Counter(p + "rejected_requests", "Requests refused, by reason.", ["reason"], registry=r)
        self.blocked = Counter(p + "rate_limiter_blocked_seconds",
                               "Time callers spent waiting for the rate limiter.", ["table", "op"], registry=r)
        self.cursor = Gauge(p + "rate_limiter_cursor", "inserts * samples_per_insert - samples.",
                            ["table"], registry=r)
        self.checkpoints = Counter(p + "checkpoints", "Checkpoints written.", ["table"], registry=r)
        self.checkpoint_duration = Histogram(p + "checkpoint_duration_seconds", "Time to write one checkpoint.",
                                             ["table"], buckets=(0.01, 0.1, 0.5, 1, 2.5, 5, 10, 30, 60, 120),
                                             registry=r)
        self.checkpoint_failures = Counter(p + "checkpoint_failures", "Checkpoint attempts that failed.", ["table"],
                                           registry=r)
        self.last_checkpoint = Gauge(p + "last_checkpoint_timestamp_seconds",
                                     "Unix time of the last checkpoint written.", ["table"], registry=r)
        self._http = None

    def serve(self, port: int, host: str = "127.0.0.1") -> int:
        """Expose /metrics over HTTP; returns the bound port (port 0 picks one)."""
        self._http, _thread = start_http_server(port, addr=host, registry=self.registry)
        return self._http.server_address[1]

    def stop(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
