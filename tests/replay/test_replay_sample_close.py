"""A sampler that waits without a deadline (math.inf: a learner waiting for data that a held
run or restarting actors do not send yet) ends at once when closed from another thread: a
stopping learner must not sit out join timeouts, or block forever, on an empty table."""
import math
import threading
import time

import pytest
from replaytest_utils import SMALL, ServerProcess, spec_file

from services.replay.client import ReplayClient

pytestmark = pytest.mark.timeout(300)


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
        # Nothing is inserted, so the consumer is waiting now and would wait forever: the table
        # is below min_size and the wait has no deadline. Its waiting that long proves nothing;
        # what counts is that it ends when closed.
        consumer.join(1.0)
        assert consumer.is_alive(), f"sampled from an empty table: {outcome}\n{server.tail()}"
        closed_at = time.monotonic()
        it.close()
        consumer.join(60)
        assert not consumer.is_alive(), f"next() still blocked 60 s after close()\n{server.tail()}"
        assert outcome == {"stopped": True}, outcome
        # Well inside the old wait (the client's deadline plus margin, or forever with math.inf).
        assert time.monotonic() - closed_at < 30
