"""A sampler that waits without a deadline (math.inf: a learner waiting for data that a held
run or restarting actors do not send yet) ends at once when closed from another thread: a
stopping learner must not sit out join timeouts, or block forever, on an empty table."""
import math
import threading

import pytest
from replaytest_utils import SMALL, ServerProcess, spec_file, wait_for

from services.replay.client import ReplayClient

pytestmark = [pytest.mark.subprocess, pytest.mark.timeout(300)]  # a replay server process (ServerProcess)


def test_close_ends_a_sample_wait_without_deadline(tmp_path):
    args = ("--spec", spec_file(tmp_path, SMALL), "--max-size", "100", "--min-size", "4", "--log-level", "WARNING")
    with ServerProcess(*args) as server, ReplayClient(server.target, timeout=60) as client:
        it = client.sample(2, timeout=math.inf)
        outcome = {}

        def consume():
            try:
                outcome["batch"] = next(it)
            except StopIteration:
                outcome["stopped"] = True
            except BaseException as err:  # reported by the asserts below
                outcome["error"] = err

        consumer = threading.Thread(target=consume, daemon=True)
        consumer.start()
        # Nothing is inserted: once the server reports the sampler waiting, it would wait
        # forever (below min_size, no deadline). What counts is that it ends when closed.
        def waiting():
            assert consumer.is_alive(), f"sampled from an empty table: {outcome}\n{server.tail()}"
            return client.info().rate_limiter.sample_waiting == 1
        wait_for(waiting, 120, what="the server to report the sampler waiting in its rate limiter", show=server.tail)
        it.close()
        # The wait had no limit, so only close() can end it: 60 s is there to turn a hang into
        # a failure, not to time the close.
        consumer.join(60)
        assert not consumer.is_alive(), f"next() still blocked 60 s after close()\n{server.tail()}"
        assert outcome == {"stopped": True}, outcome
        # And close() ended the call itself: the server no longer holds a waiting sampler.
        wait_for(lambda: client.info().rate_limiter.sample_waiting == 0, 120,
                 what="the server to end the closed sampler's wait (sample_waiting 0)", show=server.tail)
