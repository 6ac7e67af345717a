"""Prometheus metrics of a running server, scraped over HTTP."""
import re
import threading
import time
import urllib.request

import grpc
import pytest
from replaytest_utils import SMALL, ServerProcess, batch_of, free_port, spec_file, wait_for

from services.replay.client import ReplayClient
from services.replay.metrics import ReplayMetrics

pytestmark = pytest.mark.timeout(600)


def _scrape(port):
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=60).read().decode()
    values = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            values[name] = float(value)
    return values


@pytest.mark.subprocess  # a replay server process (ServerProcess)
def test_metrics_count_what_happened(tmp_path):
    port = free_port()
    with ServerProcess("--spec", spec_file(tmp_path, SMALL), "--min-size", "2", "--metrics-port", str(port),
                       "--log-level", "WARNING") as server, ReplayClient(server.target, timeout=60) as client:
        assert f"metrics on 127.0.0.1:{port}" in server.output
        with pytest.raises(grpc.RpcError):
            client.sample_batch(1, timeout=0.3)                  # blocked below min_size, then timed out
        # One sampler blocked below min_size and admitted by the inserts: its wait is counted.
        started = time.monotonic()
        blocked = threading.Thread(target=client.sample_batch, args=(2,))
        blocked.start()
        wait_for(lambda: client.info().rate_limiter.sample_waiting == 1, 120,
                 what="the server to report the sampler waiting below min_size", show=server.tail)
        client.insert(batch_of(range(3), SMALL))
        client.insert(batch_of(range(3, 6), SMALL))
        blocked.join(120)
        assert not blocked.is_alive(), f"the sampler is still waiting after 6 inserts\n{server.tail()}"
        blocked_wall = time.monotonic() - started
        for _ in range(3):
            client.sample_batch(2)
        with pytest.raises(grpc.RpcError):
            client.info(table="missing")
        m = _scrape(port)

    t = '{table="replay"}'
    assert m[f"decadqn_replay_size{t}"] == 6
    assert m[f"decadqn_replay_max_size{t}"] == 10_000
    assert m[f"decadqn_replay_inserted_sequences_total{t}"] == 6
    assert m[f"decadqn_replay_sampled_sequences_total{t}"] == 8
    assert m[f"decadqn_replay_inserted_bytes_total{t}"] == 6 * SMALL.sequence_nbytes
    assert m[f"decadqn_replay_sampled_bytes_total{t}"] == 8 * SMALL.sequence_nbytes
    assert m[f"decadqn_replay_insert_latency_seconds_count{t}"] == 2
    assert m[f"decadqn_replay_sample_latency_seconds_count{t}"] == 4
    assert 'decadqn_replay_insert_latency_seconds_bucket{le="5e-05",table="replay"}' in m  # sub-ms buckets
    # Only the admitted sampler's wait counts (the timed-out call adds nothing), and no more
    # than the test saw it wait; inserts never wait without a ratio.
    assert 0 < m['decadqn_replay_rate_limiter_blocked_seconds_total{op="sample",table="replay"}'] <= blocked_wall
    assert m['decadqn_replay_rate_limiter_blocked_seconds_total{op="insert",table="replay"}'] == 0
    assert m['decadqn_replay_rejected_requests_total{reason="deadline"}'] == 1
    assert m['decadqn_replay_rejected_requests_total{reason="unknown_table"}'] == 1
    # Only _total counters, base units.
    assert not [n for n in m if re.match(r"decadqn_replay_\w+_(ms|milliseconds|kb|mb)\b", n)]


def test_each_server_object_has_its_own_registry():
    a, b = ReplayMetrics(), ReplayMetrics()
    a.inserted.labels("t").inc(3)
    assert b.registry.get_sample_value("decadqn_replay_inserted_sequences_total", {"table": "t"}) is None
    assert a.registry.get_sample_value("decadqn_replay_inserted_sequences_total", {"table": "t"}) == 3
