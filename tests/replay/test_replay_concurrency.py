"""8 writers and 2 samplers on one server: everything acknowledged is sampled intact, never
twice in one batch; every key always maps to the same sequence."""
import threading

import pytest
from replaytest_utils import ServerProcess, check_batch, make_sequence

from services.replay.client import ReplayClient

WRITERS, PER_WRITER, BATCH = 8, 40, 32
# Limits for what will happen (the writers finish, every sequence gets sampled): generous,
# as the waits end as soon as it has happened; a loaded machine may take many times longer.
CALL_S, DONE_S = 120, 300


@pytest.mark.subprocess  # a replay server process (ServerProcess)
@pytest.mark.timeout(1200)
def test_concurrent_writers_and_samplers_lose_and_corrupt_nothing():
    with ServerProcess("--spec", "overcooked-paper", "--max-size", "400", "--min-size", str(BATCH),
                       "--log-level", "WARNING") as server:
        acked: set[int] = set()
        key_to_uid: dict[int, int] = {}
        seen: set[int] = set()
        lock = threading.Lock()
        writers_done = threading.Event()
        stop = threading.Event()
        errors: list[BaseException] = []
        batches = [0]

        def write(w: int) -> None:
            try:
                with ReplayClient(server.target, timeout=CALL_S) as client, \
                        client.writer(batch_sequences=5, max_in_flight_bytes=1 << 20) as writer:
                    uids = [w * 1000 + i for i in range(PER_WRITER)]
                    for uid in uids:
                        writer.append(make_sequence(uid))
                    writer.flush()
                    assert writer.acked_sequences == PER_WRITER
                    with lock:
                        acked.update(uids)
            except BaseException as err:  # surfaced by the main thread
                errors.append(err)
                stop.set()  # the samplers would wait for its sequences in vain

        def sample() -> None:
            try:
                with ReplayClient(server.target, timeout=CALL_S) as client, \
                        client.sample(BATCH, with_keys=True, prefetch=2) as it:
                    for batch in it:
                        uids = check_batch(batch)
                        keys = batch["_key"].tolist()
                        assert len(set(keys)) == BATCH and len(set(uids)) == BATCH, "duplicate in one batch"
                        with lock:
                            for key, uid in zip(keys, uids):
                                assert key_to_uid.setdefault(key, uid) == uid, f"key {key} changed content"
                            seen.update(uids)
                            batches[0] += 1
                            if writers_done.is_set() and acked <= seen:
                                stop.set()
                        if stop.is_set():
                            return
            except BaseException as err:
                errors.append(err)
                stop.set()

        samplers = [threading.Thread(target=sample) for _ in range(2)]
        writers = [threading.Thread(target=write, args=(w,)) for w in range(WRITERS)]
        for t in samplers + writers:
            t.start()
        for t in writers:
            t.join(DONE_S)
        assert not any(t.is_alive() for t in writers), \
            f"writers still running after {DONE_S}s: {len(acked)} acknowledged, errors {errors}\n{server.tail()}"
        writers_done.set()
        assert stop.wait(DONE_S), (f"not every acknowledged sequence was sampled within {DONE_S}s: "
                                   f"{len(acked - seen)} missing after {batches[0]} batches, errors {errors}\n"
                                   f"{server.tail()}")
        for t in samplers:
            t.join(DONE_S)
        assert not any(t.is_alive() for t in samplers), f"samplers still running\n{server.tail()}"
        assert not errors, errors
        assert len(acked) == WRITERS * PER_WRITER
        assert seen == acked  # nothing sampled that was not written
        with ReplayClient(server.target, timeout=CALL_S) as client:
            info = client.info()
        assert (info.size, info.inserts) == (WRITERS * PER_WRITER, WRITERS * PER_WRITER)
        assert info.samples >= batches[0] * BATCH
        assert len(key_to_uid) == WRITERS * PER_WRITER
