"""Rate limiting over the wire: samplers wait below min_size and when ahead of the ratio,
inserters when too far ahead of the samplers; both resume when the other side moves and
get DEADLINE_EXCEEDED when their deadline passes."""
import math
import threading
import time

import grpc
import pytest
from replaytest_utils import SMALL, ServerProcess, batch_of, spec_file, status_of, wait_for

from services.proto_gen.decadqn.v1 import replay_pb2, replay_pb2_grpc
from services.replay.client import ReplayClient

pytestmark = [pytest.mark.subprocess, pytest.mark.timeout(600)]  # replay server processes (ServerProcess)


def _in_thread(fn):
    result = {}

    def run():
        try:
            result["value"] = fn()
        except BaseException as err:  # checked by the test
            result["error"] = err

    t = threading.Thread(target=run)
    t.start()
    return t, result


# Waits for calls that will complete: generous, they return as soon as the call does.
DONE_S = 120.0


def _finished(t, result, what, server):
    """Join a call's thread; fail naming the call, with its result and the server's output."""
    t.join(DONE_S)
    assert not t.is_alive(), f"{what} still waiting after {DONE_S:g}s\n{server.tail()}"
    assert "error" not in result, f"{what} failed: {result['error']!r}\n{server.tail()}"
    return result["value"]


def _waiting_in_server(client, op, t, result, server, what):
    """Return once the server reports the call of thread t waiting in its rate limiter
    (Info's {op}_waiting); fail at once, with `what`, if that call ended instead."""
    seen = {}

    def blocked():
        assert t.is_alive(), f"{what}: {result}\n{server.tail()}"
        seen["rate_limiter"] = client.info(timeout=DONE_S).rate_limiter
        return getattr(seen["rate_limiter"], f"{op}_waiting") == 1

    wait_for(blocked, DONE_S, what=f"the server to report the {op} call waiting in its rate limiter",
             show=lambda: f"its rate limiter last: {seen.get('rate_limiter')}\n{server.tail()}")


def test_samplers_and_inserters_block_resume_and_time_out(tmp_path):
    # spi 2, min_size 4, error_buffer 6: cursor = 2*inserts - samples kept in [2, 14].
    args = ("--spec", spec_file(tmp_path, SMALL), "--max-size", "100", "--min-size", "4",
            "--samples-per-insert", "2", "--error-buffer", "6", "--log-level", "WARNING")
    with ServerProcess(*args) as server, ReplayClient(server.target, timeout=DONE_S) as client:
        uid = iter(range(1000))

        def insert(n, timeout=DONE_S):
            return client.insert(batch_of([next(uid) for _ in range(n)], SMALL), timeout=timeout)

        # Below min_size: the sampler waits its full deadline.
        started = time.monotonic()
        assert status_of(lambda: client.sample_batch(2, timeout=0.5)) == grpc.StatusCode.DEADLINE_EXCEEDED
        assert time.monotonic() - started >= 0.45

        # A blocked sampler resumes once min_size is reached. The other side moves only once the
        # server says the call is waiting, so each of these calls is certainly blocked there.
        blocked_wall = {"sample": 0.0, "insert": 0.0}
        started = time.monotonic()
        t, result = _in_thread(lambda: client.sample_batch(2, timeout=DONE_S))
        _waiting_in_server(client, "sample", t, result, server, "sampled below min_size")
        insert(4)                                          # cursor 8
        assert len(_finished(t, result, "the sampler waiting for min_size", server)["action"]) == 2  # cursor 6
        blocked_wall["sample"] += time.monotonic() - started

        client.sample_batch(2)                             # cursor 4
        client.sample_batch(2)                             # cursor 2 = min_diff
        # Ahead of the ratio: waits for inserts, and times out.
        assert status_of(lambda: client.sample_batch(2, timeout=0.4)) == grpc.StatusCode.DEADLINE_EXCEEDED
        started = time.monotonic()
        t, result = _in_thread(lambda: client.sample_batch(2, timeout=DONE_S))
        _waiting_in_server(client, "sample", t, result, server, "sampled ahead of the ratio")
        insert(1)                                          # cursor 4, the waiting sample takes it to 2
        _finished(t, result, "the sampler waiting for an insert", server)
        blocked_wall["sample"] += time.monotonic() - started

        insert(6)                                          # cursor 14 = max_diff
        # Inserter ahead of the samplers: waits, times out, stores nothing.
        assert status_of(lambda: insert(1, timeout=0.4)) == grpc.StatusCode.DEADLINE_EXCEEDED
        assert client.info().inserts == 11
        started = time.monotonic()
        t, result = _in_thread(lambda: insert(1))
        _waiting_in_server(client, "insert", t, result, server, "inserted beyond the error buffer")
        client.sample_batch(2)                             # cursor 12: room for one insert
        _finished(t, result, "the inserter waiting for a sample", server)
        blocked_wall["insert"] += time.monotonic() - started

        info = client.info()
        assert (info.inserts, info.samples, info.size) == (12, 10, 12)
        assert info.rate_limiter.cursor == 14.0
        assert (info.rate_limiter.min_diff, info.rate_limiter.max_diff) == (2.0, 14.0)
        # The calls seen waiting were admitted later, so their waits are counted (> 0); only
        # admitted calls count (the timed-out ones add nothing), and no more than the test saw
        # them wait. How long they waited depends on the machine: no other bound.
        assert 0 < info.rate_limiter.sample_blocked_seconds <= blocked_wall["sample"]
        assert 0 < info.rate_limiter.insert_blocked_seconds <= blocked_wall["insert"]
        assert (info.rate_limiter.sample_waiting, info.rate_limiter.insert_waiting) == (0, 0)

        # A batch wider than the band could never be admitted: refused at once.
        assert status_of(lambda: client.sample_batch(13)) == grpc.StatusCode.INVALID_ARGUMENT


def test_call_deadline_alone_bounds_the_wait(tmp_path):
    """A plain gRPC client that sets only a call deadline gets DEADLINE_EXCEEDED on time."""
    with ServerProcess("--spec", spec_file(tmp_path, SMALL), "--min-size", "2", "--log-level", "WARNING") as server:
        channel = grpc.insecure_channel(server.target)
        stub = replay_pb2_grpc.ReplayServiceStub(channel)
        started = time.monotonic()
        with pytest.raises(grpc.RpcError) as err:
            list(stub.Sample(replay_pb2.SampleRequest(table="replay", batch_size=1, num_batches=1), timeout=0.5))
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        # Not before the deadline. No upper bound on the client's side (its own deadline ends
        # the call there whatever the server does); what must not outlive the deadline is the
        # server's wait: it lets the call go.
        assert time.monotonic() - started >= 0.45
        wait_for(lambda: stub.Info(replay_pb2.InfoRequest(), timeout=60).tables[0].rate_limiter.sample_waiting == 0,
                 DONE_S, what="the server to end the expired call's wait (sample_waiting 0)", show=server.tail)
        # The server is still fine and counted nothing.
        info = stub.Info(replay_pb2.InfoRequest(), timeout=60).tables[0]
        assert (info.size, info.samples) == (0, 0)
        channel.close()


def test_learner_can_wait_without_limit_for_min_size(tmp_path):
    with ServerProcess("--spec", spec_file(tmp_path, SMALL), "--min-size", "3", "--log-level", "WARNING") as server, \
            ReplayClient(server.target, timeout=0.5) as client:
        t, result = _in_thread(lambda: client.sample_batch(3, timeout=math.inf))
        _waiting_in_server(client, "sample", t, result, server, "the unlimited sampler ended")
        # The call began before the server reported it, so a deadline of the client's default
        # timeout (0.5 s) would have passed 1.5 s after that: still waiting then (a safe sleep,
        # it cannot fail falsely).
        time.sleep(1.5)
        assert t.is_alive() and client.info(timeout=DONE_S).rate_limiter.sample_waiting == 1, \
            f"the unlimited sampler ended: {result}\n{server.tail()}"
        client.insert(batch_of(range(3), SMALL), timeout=DONE_S)
        batch = _finished(t, result, "the unlimited sampler", server)
        assert sorted(batch["param_version"]) == [0, 1, 2]
