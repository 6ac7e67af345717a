"""Reverb's rate limiter rules, checked on the limiter itself."""
import pytest

from services.replay.rate_limiter import RateLimiter


def test_min_size_only_gates_sampling_on_size():
    lim = RateLimiter(min_size=3)
    assert not lim.can_sample(1, size=2)
    assert lim.can_sample(100, size=3)
    assert lim.can_insert(1_000_000, size=10)


def test_ratio_band_blocks_both_sides():
    # spi 2, min_size 2, error_buffer 3: cursor inserts*2 - samples must stay in [4-3, 4+3] = [1, 7].
    lim = RateLimiter(min_size=2, samples_per_insert=2.0, error_buffer=3.0)
    assert (lim.min_diff, lim.max_diff) == (1.0, 7.0)
    assert lim.can_insert(2, size=0)          # reaching min_size is always allowed
    lim.inserts = 2                           # cursor 4
    assert lim.can_sample(3, size=2)          # 4 - 3 = 1 >= 1
    assert not lim.can_sample(4, size=2)      # 4 - 4 = 0 < 1: sampler ahead of the ratio
    assert lim.can_insert(1, size=2)          # 6 <= 7
    assert not lim.can_insert(2, size=2)      # 8 > 7: inserter ahead of the ratio
    lim.samples = 3                           # cursor 1
    assert lim.can_insert(3, size=2)          # 8 - 3 = 5 <= 7
    assert not lim.can_sample(1, size=2)


def test_inserts_below_min_size_never_wait():
    lim = RateLimiter(min_size=10, samples_per_insert=1.0, error_buffer=1.0)
    assert lim.can_insert(10, size=0)
    assert not lim.can_insert(12, size=0)     # 12 > max_diff 11 once past min_size


def test_requests_larger_than_the_band_are_refused_up_front():
    lim = RateLimiter(min_size=1, samples_per_insert=4.0, error_buffer=8.0)
    assert lim.never_admits("sample", 16) is None
    assert "error_buffer" in lim.never_admits("sample", 17)
    assert lim.never_admits("insert", 4) is None
    assert lim.never_admits("insert", 5) is not None
    assert RateLimiter(min_size=1).never_admits("sample", 10**9) is None


@pytest.mark.parametrize("kwargs", [
    {"min_size": 0},
    {"samples_per_insert": 1.0},                          # no error buffer
    {"samples_per_insert": 4.0, "error_buffer": 2.0},     # narrower than one insert
    {"samples_per_insert": -1.0, "error_buffer": 2.0},
])
def test_bad_configs_are_rejected(kwargs):
    with pytest.raises(ValueError):
        RateLimiter(**kwargs)


def test_a_restored_learner_gets_back_the_batches_it_drew_and_never_applied():
    """Table.align_samples: the limiter's sample count becomes what the restored learner has
    used, so the batches in flight at a stop are not lost to the run's budget."""
    import time

    from replaytest_utils import SMALL, batch_of

    from services.replay.table import Table, WaitTimeout

    # spi 2, min_size 4, error_buffer 8: the cursor 2*inserts - samples stays in [0, 16].
    table = Table("t", 100, RateLimiter(min_size=4, samples_per_insert=2.0, error_buffer=8.0), spec=SMALL, seed=0)
    soon = lambda: time.monotonic() + 0.1  # noqa: E731
    table.insert(batch_of(range(8), SMALL), 8, deadline=soon())   # cursor 16
    for _ in range(8):
        table.sample(2, deadline=soon())                           # 8 batches drawn: cursor 0
    assert table.limiter.samples == 16
    with pytest.raises(WaitTimeout):
        table.sample(2, deadline=soon())                           # 16 - 16 - 2 < 0: blocked
    # The learner's checkpoint had applied 5 of the 8 batches (10 sequences): 3 come back.
    assert table.align_samples(10) == -6
    assert table.limiter.samples == 10 and table.limiter.cursor == 6
    for _ in range(3):
        table.sample(2, deadline=soon())                           # cursor 4, 2, 0: admitted
    with pytest.raises(WaitTimeout):
        table.sample(2, deadline=soon())
    with pytest.raises(ValueError):
        table.align_samples(-1)


@pytest.mark.parametrize("side", ["sample", "insert"])
def test_the_time_a_call_was_blocked_is_counted_once_it_is_admitted(side):
    """Deterministic: the blocked call signals from inside its wait (the limiter's second
    check runs after the wait's clock started), and only then is it unblocked, at least
    HOLD_S later; so it waited at least HOLD_S however slow the machine is."""
    import threading
    import time

    from replaytest_utils import SMALL, batch_of

    from services.replay.table import Table

    HOLD_S, LIMIT_S = 0.2, 120.0
    # min_size 1, spi 1, error_buffer 1: the cursor inserts - samples stays in [0, 2].
    table = Table("t", 100, RateLimiter(min_size=1, samples_per_insert=1.0, error_buffer=1.0), spec=SMALL, seed=0)
    if side == "insert":
        table.insert(batch_of(range(2), SMALL), 2)                 # cursor 2 = max_diff: the next insert waits
    check = getattr(table.limiter, f"can_{side}")
    checks, waiting = [], threading.Event()

    def observed(n, size):
        ok = check(n, size)
        checks.append(ok)
        if not ok and len(checks) >= 2:
            waiting.set()
        return ok

    setattr(table.limiter, f"can_{side}", observed)
    result = {}

    def blocked():
        deadline = time.monotonic() + LIMIT_S
        if side == "sample":
            result["waited"] = table.sample(1, deadline=deadline)[3]
        else:
            result["waited"] = table.insert(batch_of([2], SMALL), 1, deadline=deadline)[2]

    t = threading.Thread(target=blocked)
    t.start()
    assert waiting.wait(LIMIT_S), f"the {side} did not block: checks {checks}"
    time.sleep(HOLD_S)
    if side == "sample":
        table.insert(batch_of(range(2), SMALL), 2)
    else:
        table.sample(1)
    t.join(LIMIT_S)
    assert not t.is_alive() and "waited" in result, f"the {side} was not admitted: checks {checks}"
    assert result["waited"] >= HOLD_S
    blocked_s = table.stats.sample_blocked_s if side == "sample" else table.stats.insert_blocked_s
    assert blocked_s == result["waited"]
