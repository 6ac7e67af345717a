"""The learner's sample stream meets every replay server it reaches. A replay restarted
from its checkpoint on the same address counts that checkpoint's samples, not what this
learner took: the stream must notice the new server and set the count (before: the sample
iterator reopened the stream by itself, unseen, and a run came out 2 updates short of its
target). Against real servers on 127.0.0.1."""
from __future__ import annotations

import logging
import time

from replaytest_utils import SMALL, batch_of, free_port

from services.replay.client import ReplayClient
from services.replay.server import ReplayServer, ServerConfig, TableConfig
from services.roles.learner import BatchStream

BATCH, INSERTS = 4, 16


def _server(port: int, ckpt: str) -> ReplayServer:
    # One sample per insert, min_size and error_buffer INSERTS: the INSERTS sequences allow
    # exactly INSERTS / BATCH batches, so the limiter's count decides how many the stream gets.
    table = TableConfig(max_size=256, spec=SMALL, min_size=INSERTS, samples_per_insert=1.0,
                        error_buffer=float(INSERTS))
    return ReplayServer(ServerConfig(host="127.0.0.1", port=port, tables=[table], checkpoint_dir=ckpt,
                                     checkpoint_interval_s=3600))


def _until(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = predicate()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"waited {timeout:.0f}s for {what}")


def _started(srv: ReplayServer):
    try:
        return srv.start()
    except (RuntimeError, OSError):
        return None


def _take_until_met(stream, calls: list, got: int, limit_s: float = 60) -> int:
    """Take every batch that comes until the stream has met a new server and nothing more
    comes (or limit_s); returns `got` plus what was taken."""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        if stream.get(timeout=3) is not None:
            got += 1
        elif calls:
            break
    return got


def test_a_replay_restarted_on_the_same_address_gets_the_learners_sample_count(tmp_path):
    old = _server(free_port(), str(tmp_path))  # restarted on it: a port no connection is given
    port = old.start()
    target = f"127.0.0.1:{port}"
    ReplayClient(target).insert(batch_of(list(range(INSERTS)), SMALL))
    old.checkpoint_all()  # 16 inserts, 0 samples: what the restarted server will count
    now = {"server": old}
    calls: list[tuple[int, int]] = []

    def on_new_server(taken: int) -> int:
        calls.append((taken, stream.received))
        return next(iter(now["server"].tables.values())).align_samples(taken)

    stream = BatchStream(lambda: target, None, batch_size=BATCH, group=1, prefetch=1, depth=1,
                         reconnect_timeout_s=60, connect_timeout_s=10, log=logging.getLogger("test"),
                         on_new_server=on_new_server)
    new = None
    try:
        got = 0
        for _ in range(2):  # the learner takes 2; the old server has drawn more, in flight
            assert stream.get(timeout=30) is not None, "no batch from the first server"
            got += 1
        old.stop(grace=0, checkpoint=False)  # a crash: the checkpoint has none of these samples
        new = _server(port, str(tmp_path))
        _until(lambda: _started(new), 60, f"port {port} free again")
        now["server"] = new
        assert next(iter(new.tables.values())).limiter.samples == 0  # as checkpointed
        # The learner goes on taking what comes: every batch the run's inserts allow, each
        # once, those the old server gave and the rest from the new one. Unaligned, the new
        # one would give all 4 again.
        got = _take_until_met(stream, calls, got)
        assert len(calls) == 1, f"the stream met the restarted replay {len(calls)} times"
        taken, received = calls[0]
        assert taken == received * BATCH and 2 <= received <= INSERTS // BATCH, calls
        assert stream.received == got == INSERTS // BATCH, (stream.received, got, calls)
        assert next(iter(new.tables.values())).limiter.samples == INSERTS
    finally:
        stream.close()
        for srv in (old, new):
            if srv is not None:
                srv.stop(grace=0, checkpoint=False)


def test_a_replay_restarted_between_the_learners_info_and_its_sample_is_met_before_it_is_sampled(tmp_path):
    # The window forced: the stream's Info reaches the old server, then the old one crashes
    # and a restored one takes the port before the Sample call. The Sample names the start
    # it met (expect_server_id): the new one answers ABORTED and the stream meets it first.
    old = _server(free_port(), str(tmp_path))  # restarted on it: a port no connection is given
    port = old.start()
    target = f"127.0.0.1:{port}"
    ReplayClient(target).insert(batch_of(list(range(INSERTS)), SMALL))
    old.checkpoint_all()
    now = {"server": old}
    calls: list[tuple[int, int]] = []
    swap = {"armed": False, "done": False}

    def on_new_server(taken: int) -> int:
        calls.append((taken, stream.received))
        return next(iter(now["server"].tables.values())).align_samples(taken)

    class Stream(BatchStream):
        def _meet(self, client):
            super()._meet(client)
            if swap["armed"] and not swap["done"]:
                swap["done"] = True
                now["server"].stop(grace=0, checkpoint=False)
                new = _server(port, str(tmp_path))
                _until(lambda: _started(new), 60, f"port {port} free again")
                now["server"] = new

    stream = Stream(lambda: target, None, batch_size=BATCH, group=1, prefetch=1, depth=1,
                    reconnect_timeout_s=60, connect_timeout_s=10, log=logging.getLogger("test"),
                    on_new_server=on_new_server)
    try:
        got = 0
        for _ in range(2):
            assert stream.get(timeout=30) is not None, "no batch from the first server"
            got += 1
        swap["armed"] = True
        stream._iterator.close()  # the stream reconnects: Info (old server), swap, Sample
        got = _take_until_met(stream, calls, got)
        assert swap["done"], "the stream did not reconnect"
        assert len(calls) == 1, f"the stream met the replay restarted in its Info-Sample window {len(calls)} times"
        assert stream.received == got == INSERTS // BATCH, (stream.received, got, calls)
        assert next(iter(now["server"].tables.values())).limiter.samples == INSERTS
    finally:
        stream.close()
        now["server"].stop(grace=0, checkpoint=False)
