"""Nothing acknowledged is lost: requests that overtake each other, a writer shared by
threads, a replay killed between two checkpoints, and a port a live server holds. Against
real servers on 127.0.0.1 (the crash: a server process killed with SIGKILL)."""
from __future__ import annotations

import functools
import signal
import socket
import threading
import urllib.request

import pytest
from replaytest_utils import (
    SMALL,
    ServerProcess,
    batch_of,
    check_batch,
    free_port,
    make_sequence,
    raw_insert,
    spec_file,
    wait_for,
)

from services.params.server import ParameterServer
from services.replay import client as replay_client
from services.replay.client import ReplayClient, make_insert_request
from services.replay.server import ReplayServer, ServerConfig, TableConfig
from services.replay.table import NumberRanges, WriterLog


@pytest.fixture
def serve(serve):
    """The shared server, with room for every sequence these tests insert."""
    return functools.partial(serve, max_size=4096)


def _stored_uids(target: str, n: int) -> list[int]:
    """Every uid in a table of n sequences, by sampling all n without replacement."""
    return sorted(check_batch(ReplayClient(target).sample_batch(n)))


def _send_raw(target: str, requests: list[bytes]) -> list:
    channel, call = raw_insert(target)
    with channel:
        return list(call(iter(requests), timeout=30))


# -- dedupe under reordering ---------------------------------------------------------------
def test_a_request_overtaken_by_a_later_one_is_still_stored(serve):
    """Number 2 arriving after 3 was answered "duplicate" and dropped."""
    _, target = serve()
    reqs = {n: make_insert_request(batch_of([n], SMALL), "replay", None, 5.0, ("w", n)) for n in (1, 2, 3)}
    acks = _send_raw(target, [reqs[1], reqs[3], reqs[2], reqs[2], reqs[3]])
    assert [a.duplicate for a in acks] == [False, False, False, True, True]
    assert [a.first_key for a in acks] == [0, 1, 2, 2, 1]
    assert _stored_uids(target, 3) == [1, 2, 3]
    info = ReplayClient(target).info(writer_id="w")
    assert (info.writer.requests, info.writer.floor, info.writer.highest, info.writer.gaps) == (3, 3, 3, 0)


def test_concurrent_inserts_on_one_client_are_all_stored(serve):
    """Four threads x 100 inserts on one client: each acknowledged insert stored once."""
    _, target = serve()
    client = ReplayClient(target)
    barrier = threading.Barrier(4)
    keys, errors = [], []

    def work(t: int) -> None:
        barrier.wait()
        try:
            for i in range(100):
                keys.append(int(client.insert(batch_of([t * 1000 + i], SMALL))[0]))
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(120)
    assert not errors
    info = ReplayClient(target).info(writer_id=client._numbering.writer_id)
    assert len(keys) == 400 and sorted(keys) == list(range(400))
    assert info.inserts == 400 and info.writer.requests == 400 and info.writer.gaps == 0
    assert _stored_uids(target, 400) == sorted(t * 1000 + i for t in range(4) for i in range(100))


def test_one_writer_shared_by_threads_numbers_requests_in_the_order_it_queues_them(serve):
    _, target = serve()
    client = ReplayClient(target)
    writer = client.writer(max_in_flight_bytes=1 << 30)
    barrier = threading.Barrier(4)

    def work(t: int) -> None:
        barrier.wait()
        for i in range(50):
            writer.append_batch(batch_of([t * 1000 + i], SMALL))

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(120)
    writer.close()
    assert writer.acked_sequences == 200 and writer.duplicates == 0
    assert client.info().inserts == 200
    assert _stored_uids(target, 200) == sorted(t * 1000 + i for t in range(4) for i in range(50))


def test_the_writer_log_gives_up_on_a_gap_only_after_a_window_and_still_stores_it_late():
    log = WriterLog(window=4)
    for n in (1, 3, 4, 5, 6):
        log.record(("w", n), n, 1)
    a = log.account("w")
    assert (a.floor, a.gaps, log.seen(("w", 2))) == (1, 1, None)  # 2 is missing, not a duplicate
    log.record(("w", 7), 7, 1)  # five stored above the gap: 2 is given up on
    a = log.account("w")
    assert a.floor == 7 and list(a.given_up) == [2] and a.gaps == 1
    assert log.seen(("w", 2)) is None and log.seen(("w", 3)) == 3
    log.record(("w", 2), 8, 1)  # it came after all: stored, the gap closed
    assert log.account("w").gaps == 0 and log.seen(("w", 2)) == 8 and not log.account("w").given_up
    again = WriterLog.from_json(log.to_json())
    assert again.account("w") == log.account("w")


def test_a_resend_later_than_4096_given_up_numbers_is_still_stored_not_called_a_duplicate():
    # Before: the given-up numbers were a FIFO of 4096; an older one then read as stored
    # (<= floor, not remembered as missing) and its late resend was answered "duplicate".
    log = WriterLog(window=4)
    for n in range(2, 2 * 6000 + 1, 2):  # every odd number goes missing: 6000 gaps, all given up
        log.record(("w", n), n, 1)
    a = log.account("w")
    assert a.gaps == 6000 and len(a.given_up) >= 5990
    assert log.seen(("w", 1)) is None and log.seen(("w", 2)) == 0  # 1 was never stored; 2 was
    log.record(("w", 1), 99_999, 1)  # the oldest gap's resend, very late: stored
    assert log.account("w").gaps == 5999 and 1 not in log.account("w").given_up
    assert log.seen(("w", 1)) == 99_999
    again = WriterLog.from_json(log.to_json())  # exact through a checkpoint, as ranges
    assert again.account("w") == log.account("w") and len(log.to_json()["w"]["given_up"]) < 6000


def test_a_writer_is_never_forgotten_beyond_4096_writers_so_its_resend_is_not_stored_twice():
    # Before: the 4097th writer evicted the least recently seen; that writer's resend was then
    # stored again and its account restarted (a false gap count, a false loss in the summary).
    log = WriterLog()
    for n in (1, 2, 3):
        log.record(("old", n), 10 * n, 1)
    for w in range(5000):  # every actor restart makes a writer; a long run makes thousands
        log.record((f"w{w}", 1), 0, 1)
    assert len(log) == 5001
    assert log.seen(("old", 2)) == 0  # a duplicate (first key no longer remembered), not new
    assert log.account("old").requests == 3 and log.account("old").floor == 3
    log.record(("old", 4), 40, 1)  # it comes back: its account carries on, active again
    assert (log.account("old").requests, log.account("old").gaps, log.seen(("old", 4))) == (4, 0, 40)
    assert log.gaps == 0
    log.record(("w7", 3), 0, 1)  # an idle writer with a gap: counted exactly, active or idle
    assert log.gaps == 1
    again = WriterLog.from_json(log.to_json())
    assert len(again) == 5001 and again.gaps == 1 and again.account("w7") == log.account("w7")


def test_number_ranges_are_exact_and_load_the_plain_numbers_of_older_checkpoints():
    r = NumberRanges()
    for n in (5, 3, 4, 9, 1):
        r.add(n)
    assert r.to_json() == [[1, 1], [3, 5], [9, 9]] and len(r) == 5 and 4 in r and 2 not in r
    r.discard(4)
    assert r.to_json() == [[1, 1], [3, 3], [5, 5], [9, 9]]
    r.add(2)
    assert r.to_json() == [[1, 3], [5, 5], [9, 9]]
    assert NumberRanges.from_json([7, 2, 3]) == NumberRanges([[2, 3], [7, 7]])


def test_a_v1_checkpoints_writer_entries_load_as_a_floor():
    log = WriterLog.from_json({"w": [5, [[4, 10], [5, 12]]]})
    assert log.seen(("w", 3)) == 0 and log.seen(("w", 5)) == 12 and log.seen(("w", 6)) is None
    assert log.account("w").gaps == 0


# -- a replay killed between checkpoints ------------------------------------------------------
def _crash_and_restart(tmp_path, server: ServerProcess, spec: str) -> ServerProcess:
    port = server.port
    assert server.stop(signal.SIGKILL) == -signal.SIGKILL
    return ServerProcess(*_server_args(tmp_path, spec), port=port)


def _server_args(tmp_path, spec: str) -> tuple[str, ...]:
    return ("--spec", spec, "--max-size", "64", "--checkpoint-dir", str(tmp_path / "ckpt"),
            "--checkpoint-interval", "3600", "--metrics-port", str(free_port()))


def _metric(server: ServerProcess, name: str) -> float:
    line = next(line for line in server.lines if line.startswith("replay: "))
    address = line.split("metrics on ", 1)[1].split(",")[0].strip()
    text = urllib.request.urlopen(f"http://{address}/metrics", timeout=10).read().decode()
    return sum(float(l.split()[-1]) for l in text.splitlines() if l.startswith(name + "{"))


@pytest.mark.subprocess
@pytest.mark.parametrize("resend", [True, False], ids=["durable-acks", "memory-acks"])
def test_a_replay_killed_between_checkpoints_loses_no_acknowledged_insert(tmp_path, resend):
    """3 inserts, a checkpoint, 2 more acknowledged, SIGKILL, a restart from the checkpoint
    on the same port, 1 more. With durable acks the writer resends the 2 the checkpoint
    lacks: 6 acknowledged, 6 stored, each once. Without (max_unconfirmed_bytes=0, the old
    writer) the 2 are lost, and counted: the server sees the gap."""
    spec = spec_file(tmp_path, SMALL)
    server = ServerProcess(*_server_args(tmp_path, spec), port=free_port())
    try:
        client = ReplayClient(server.target, timeout=30, retries=30)
        writer = client.writer(batch_sequences=1, max_unconfirmed_bytes=(64 << 20) if resend else 0)
        for uid in (1, 2, 3):
            writer.append(make_sequence(uid, SMALL))
        writer.flush()
        client.checkpoint()
        for uid in (4, 5):
            writer.append(make_sequence(uid, SMALL))
        writer.flush()
        assert writer.acked_sequences == 5
        assert writer.unconfirmed_bytes > 0 if resend else writer.unconfirmed_bytes == 0
        server = _crash_and_restart(tmp_path, server, spec)
        writer.append(make_sequence(6, SMALL))
        writer.close(timeout=120)
        info = ReplayClient(server.target).info(writer_id=writer.writer_id)
        assert writer.acked_sequences == 6
        if resend:
            assert writer.resent_requests == 2, server.tail()
            assert info.inserts == 6 and info.writer.gaps == 0 and info.writer_gaps == 0
            assert _stored_uids(server.target, 6) == [1, 2, 3, 4, 5, 6]
            assert _metric(server, "decadqn_replay_writer_gaps") == 0
        else:
            assert writer.resent_requests == 0
            assert info.inserts == 4 and info.writer.gaps == 2 and info.writer_gaps == 2
            assert _stored_uids(server.target, 4) == [1, 2, 3, 6]
            assert _metric(server, "decadqn_replay_writer_gaps") == 2
    finally:
        server.stop()


@pytest.mark.subprocess
def test_a_replay_that_lost_its_checkpoint_directory_is_named_by_the_writers_it_lost(tmp_path, caplog):
    """5 inserts made durable (the writer forgets them), SIGKILL, the checkpoint directory
    removed, a restart on the same port: the new server starts empty, and the writer says at
    once that the 5 are lost (it cannot resend them), counted exactly; 2 undurable ones are
    resent and stored."""
    import shutil

    spec = spec_file(tmp_path, SMALL)
    server = ServerProcess(*_server_args(tmp_path, spec), port=free_port())
    try:
        client = ReplayClient(server.target, timeout=30, retries=30)
        writer = client.writer(batch_sequences=1, max_unconfirmed_bytes=64 << 20)
        for uid in range(1, 6):
            writer.append(make_sequence(uid, SMALL))
        writer.flush()
        client.checkpoint()
        for uid in (6, 7):
            writer.append(make_sequence(uid, SMALL))
        writer.flush()
        # The acks of 6 and 7 said 1-5 are in a checkpoint: the writer keeps only 6 and 7.
        assert [r.number for r in writer._unconfirmed] == [6, 7] and writer.lost_sequences == 0
        port = server.port
        assert server.stop(signal.SIGKILL) == -signal.SIGKILL
        shutil.rmtree(tmp_path / "ckpt")
        server = ServerProcess(*_server_args(tmp_path, spec), port=port)
        with caplog.at_level("ERROR", logger="services.replay.client"):
            writer.append(make_sequence(8, SMALL))
            writer.close(timeout=120)
        assert writer.lost_sequences == 5 and writer.lost_requests == 5
        assert writer.resent_requests == 2
        said = caplog.text
        assert "holds this writer's requests up to number 0" in said and "5 requests (5 sequences)" in said, said
        assert _stored_uids(server.target, 3) == [6, 7, 8]
    finally:
        server.stop()


@pytest.mark.subprocess
def test_a_fenced_incarnations_writer_stores_nothing_more_even_after_a_restart(tmp_path):
    """An actor role's first incarnation (writer ids "s.actor0.1.") stored 3; its second counts
    what the role holds while fencing the first: from then on the first one's requests, a
    new one or one waiting in the rate limiter, and a resend to a restarted replay, are all
    refused (FAILED_PRECONDITION), so what the second runs again is stored once."""
    import grpc

    spec = spec_file(tmp_path, SMALL)
    server = ServerProcess(*_server_args(tmp_path, spec), port=free_port())
    try:
        client = ReplayClient(server.target, timeout=30, retries=30)
        old = client.writer(batch_sequences=1, id_prefix="s.actor0.1.")
        for uid in (1, 2, 3):
            old.append(make_sequence(uid, SMALL))
        old.flush()
        other = client.writer(batch_sequences=1, id_prefix="s.actor1.1.")  # another role: not fenced
        other.append(make_sequence(50, SMALL))
        other.flush()
        counted = client.info(writer_prefix="s.actor0.", fence_writer_prefixes=["s.actor0.1."]).prefix_sequences
        assert counted == 3
        old.append(make_sequence(4, SMALL))  # the zombie's next request
        with pytest.raises(grpc.RpcError) as err:
            old.close(timeout=30)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "fenced" in err.value.details()
        new = client.writer(batch_sequences=1, id_prefix="s.actor0.2.")
        for uid in (5, 6):
            new.append(make_sequence(uid, SMALL))
        other.append(make_sequence(51, SMALL))
        new.close(timeout=30)
        other.close(timeout=30)
        assert client.info(writer_prefix="s.actor0.").prefix_sequences == 5
        # No checkpoint asked for: the Info that set the fence made it durable before answering.
        server = _crash_and_restart(tmp_path, server, spec)
        # The fence is in the checkpoint: a resend from the first incarnation is refused still.
        resend = make_insert_request(batch_of([4], SMALL), "replay", None, 5.0, (old.writer_id, 4))
        with pytest.raises(grpc.RpcError) as err:
            _send_raw(server.target, [resend])
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        # What the checkpoint of the fence held: the first incarnation's 3 and the other role's
        # first; what came after it (5, 6, 51) was acknowledged in memory only (no resend here).
        assert sorted(_stored_uids(server.target, 4)) == [1, 2, 3, 50]
    finally:
        server.stop()


def test_a_writer_holding_undurable_inserts_waits_for_a_checkpoint(serve, tmp_path, monkeypatch):
    """The resend buffer is bounded: beyond it append waits until a checkpoint holds what
    it keeps, or times out saying so."""
    # The writer waits its timeout plus a margin for a server that is slow to answer (30 s):
    # here nothing answers late, so the refusal needs only the timeout.
    monkeypatch.setattr(replay_client, "_MARGIN_S", 0.0)
    _, target = serve(checkpoint_dir=str(tmp_path), checkpoint_interval_s=3600)
    client = ReplayClient(target)
    one = len(make_insert_request(batch_of([0], SMALL), "replay", None, 5.0, ("x" * 32, 1)))
    writer = client.writer(max_unconfirmed_bytes=2 * one + 16, timeout=1.0)
    writer.append_batch(batch_of([1], SMALL))
    writer.append_batch(batch_of([2], SMALL))
    writer.flush()
    assert writer.unconfirmed_bytes == 2 * one
    with pytest.raises(TimeoutError, match="in no checkpoint yet"):
        writer.append_batch(batch_of([3], SMALL))
    assert client.info().inserts == 2  # the refused request was never sent
    client.checkpoint()
    writer.append_batch(batch_of([3], SMALL))  # the writer asks, finds 1 and 2 durable, sends 3
    writer.flush()
    assert client.info().inserts == 3 and writer.unconfirmed_bytes == one
    # The refused request's number was taken back: no gap reads as a lost request.
    info = client.info(writer_id=writer.writer_id)
    assert (info.writer.highest, info.writer.gaps) == (3, 0)
    writer.close()


def test_a_server_that_keeps_no_checkpoints_of_its_own_lets_writers_keep_nothing(serve, tmp_path):
    for kw in ({}, {"checkpoint_dir": str(tmp_path), "checkpoint_interval_s": 0}):
        _, target = serve(**kw)
        with ReplayClient(target).writer() as writer:
            writer.append_batch(batch_of([1, 2], SMALL))
            writer.flush()
            assert writer.unconfirmed_bytes == 0


def test_a_writer_detached_and_resumed_on_a_new_client_is_the_same_writer(serve):
    _, target = serve()
    first = ReplayClient(target).writer(batch_sequences=1)
    first.append(make_sequence(1, SMALL))
    first.flush()
    state = first.detach()
    second = ReplayClient(target).writer(batch_sequences=1, resume=state)
    second.append(make_sequence(2, SMALL))
    second.close()
    info = ReplayClient(target).info(writer_id=first.writer_id)
    assert second.writer_id == first.writer_id and second.acked_sequences == 2
    assert (info.writer.requests, info.writer.highest, info.writer.gaps) == (2, 2, 0)


# -- exclusive ports ----------------------------------------------------------------------------
def test_a_live_replay_servers_port_is_not_shared(serve):
    """gRPC's default SO_REUSEPORT let a second server bind a live one's port (the kernel
    then splits connections between them); the fallback to a free port never ran."""
    live, target = serve()
    ReplayClient(target).insert(batch_of([1], SMALL))
    with pytest.raises((RuntimeError, OSError)):
        ReplayServer(ServerConfig(port=live.port, tables=[TableConfig(max_size=8, spec=SMALL)])).start()
    other = ReplayServer(ServerConfig(port=live.port, tables=[TableConfig(max_size=8, spec=SMALL)]))
    try:
        assert other.start(any_port_if_taken=True) != live.port
        for _ in range(20):  # new connections all reach the live server, which holds the sequence
            assert ReplayClient(target).info().inserts == 1
    finally:
        other.stop(grace=1, checkpoint=False)


def test_a_live_parameter_servers_port_is_not_shared():
    live = ParameterServer(port=0)
    port = live.start()
    try:
        with pytest.raises((RuntimeError, OSError)):
            ParameterServer(port=port).start()
        with socket.socket() as s:  # and a plain socket cannot take it either
            with pytest.raises(OSError):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
                s.bind(("127.0.0.1", port))
    finally:
        live.stop()


def test_restart_on_the_same_port_once_the_old_server_is_gone(serve, tmp_path):
    """What a crash restart does (the previous port, free again): it is taken, not a new one."""
    old, target = serve(checkpoint_dir=str(tmp_path), port=free_port())
    ReplayClient(target).insert(batch_of([1], SMALL))
    port = old.port
    old.stop(grace=1)
    srv = ReplayServer(ServerConfig(port=port, tables=[TableConfig(max_size=64, spec=SMALL)],
                                    checkpoint_dir=str(tmp_path)))
    try:
        got = wait_for(lambda: _try_start(srv), 60, what=f"port {port} free again")
        assert got == port and ReplayClient(f"127.0.0.1:{port}").info().inserts == 1
    finally:
        srv.stop(grace=1, checkpoint=False)


def _try_start(srv: ReplayServer):
    try:
        return srv.start()
    except (RuntimeError, OSError):
        return None


def test_a_request_of_a_writer_fenced_while_it_waited_in_the_rate_limiter_is_not_stored():
    # The request was admitted past the first check, then waited; the fence came meanwhile.
    import time

    from services.replay.rate_limiter import RateLimiter
    from services.replay.table import Table, WriterFenced

    table = Table("t", 100, RateLimiter(min_size=1, samples_per_insert=1.0, error_buffer=1.0), spec=SMALL, seed=0)
    table.insert(batch_of(range(2), SMALL), 2, idempotency=("s.actor0.1.a", 1))  # the next insert waits
    result = {}

    def blocked():
        try:
            table.insert(batch_of([2], SMALL), 1, deadline=time.monotonic() + 120, idempotency=("s.actor0.1.a", 2))
            result["stored"] = True
        except WriterFenced as err:
            result["fenced"] = str(err)

    t = threading.Thread(target=blocked)
    t.start()
    wait_for(lambda: table.waiting["insert"] == 1, 120, what="the insert waiting in the rate limiter")
    assert table.prefix_sequences("s.actor0.", fence=["s.actor0.1."]) == 2
    table.sample(1)  # room again: the waiting insert wakes
    t.join(120)
    assert not t.is_alive() and "fenced" in result and "stored" not in result, result
    assert table.size == 2 and table.prefix_sequences("s.actor0.") == 2


def test_what_a_writer_forgot_as_durable_is_kept_as_runs_and_counted_exactly_above_a_number():
    from services.replay.client import Forgotten

    f = Forgotten(keep=3)
    for n in range(1, 6):
        f.add(n, 16)  # one run: an actor's requests are one size
    f.add(6, 8)
    assert [list(r) for r in f.runs] == [[1, 5, 16], [6, 6, 8]]
    assert f.take_above(3) == (3, 16 + 16 + 8, True) and [list(r) for r in f.runs] == [[1, 3, 16]]
    for n, c in ((4, 1), (5, 2), (6, 3)):  # three more runs: the oldest is dropped
        f.add(n, c)
    assert f.dropped and [r[0] for r in f.runs] == [4, 5, 6]
    assert f.take_above(4) == (2, 5, True)  # above what was dropped: still exact
    assert f.take_above(0) == (1, 1, False)  # reaches into the dropped run: "at least"
