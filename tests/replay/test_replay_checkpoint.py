"""Checkpoints: a kill -9 loses only what came after the last checkpoint; SIGTERM and the
interval write one; restores bring back contents, counters and rate-limiter state."""
import json
import signal
import zipfile

import numpy as np
import pytest
from replaytest_utils import SMALL, ServerProcess, batch_of, check_batch, run_cli, spec_file, wait_for

from services.replay.client import ReplayClient

pytestmark = [pytest.mark.subprocess, pytest.mark.timeout(600)]  # replay server processes (ServerProcess)


def _args(tmp_path, *extra):
    return ("--spec", spec_file(tmp_path, SMALL), "--checkpoint-dir", str(tmp_path / "ckpt"),
            "--max-size", "64", "--min-size", "2", "--samples-per-insert", "1", "--error-buffer", "200",
            "--log-level", "WARNING", *extra)


def _contents(client, size):
    """Every stored sequence by key: one batch of exactly `size` is drawn without replacement."""
    batch = client.sample_batch(size, with_keys=True)
    keys = batch.pop("_key").tolist()
    assert len(set(keys)) == size
    check_batch(batch)
    return {k: {name: a[i].copy() for name, a in batch.items()} for i, k in enumerate(keys)}


def _counters(info):
    return (info.size, info.inserts, info.samples, info.first_key, info.rate_limiter.cursor,
            info.inserted_bytes, info.sampled_bytes)


def test_kill_9_after_checkpoint_restores_it_exactly(tmp_path):
    with ServerProcess(*_args(tmp_path)) as server, ReplayClient(server.target, timeout=60) as client:
        for start in range(0, 80, 10):                       # 80 inserts into 64 slots: the ring wrapped
            client.insert(batch_of(range(start, start + 10), SMALL))
        for _ in range(3):
            client.sample_batch(8)
        before = _contents(client, 64)
        saved = client.checkpoint()
        info = client.info()
        assert _counters(saved) == _counters(info)
        assert (saved.size, saved.inserts, saved.samples, saved.first_key) == (64, 80, 24 + 64, 16)
        client.insert(batch_of(range(100, 105), SMALL))      # after the checkpoint: lost by the kill
        client.sample_batch(4)
        assert server.kill() == -signal.SIGKILL

    with ServerProcess(*_args(tmp_path)) as server, ReplayClient(server.target, timeout=60) as client:
        restored = client.info()
        assert _counters(restored) == _counters(saved)
        assert restored.last_checkpoint_path == saved.last_checkpoint_path
        after = _contents(client, 64)
        assert after.keys() == before.keys() == set(range(16, 80))
        for key in before:
            for name in before[key]:
                np.testing.assert_array_equal(after[key][name], before[key][name])


def test_sigterm_checkpoints_and_interval_checkpoints(tmp_path):
    with ServerProcess(*_args(tmp_path, "--checkpoint-interval", "0.3")) as server, \
            ReplayClient(server.target, timeout=60) as client:
        client.insert(batch_of(range(5), SMALL))
        wait_for(lambda: client.info().checkpoints >= 1,       # the interval wrote one
                 what="the interval checkpoint", show=server.tail)
        first = client.info().last_checkpoint_path
        client.insert(batch_of(range(5, 12), SMALL))
        client.sample_batch(3)
        expected = client.info()
        assert server.stop(signal.SIGTERM) == 0                 # graceful: final checkpoint
        assert "replay stopped" in server.output

    files = sorted((tmp_path / "ckpt" / "replay").iterdir())
    assert [f.name for f in files if not f.name.startswith("ckpt-")] == []   # no temp files left
    assert len(files) <= 2                                                   # --checkpoint-keep 2
    with zipfile.ZipFile(files[-1]) as zf:
        meta = json.loads(zf.read("meta.json"))
    assert (meta["inserts"], meta["samples"], meta["size"]) == (12, 3, 12)
    assert str(files[-1]) != first
    with ServerProcess(*_args(tmp_path)) as server, ReplayClient(server.target, timeout=60) as client:
        assert _counters(client.info()) == _counters(expected)
        data = np.load(files[-1])                              # the format is plain npz
        assert data["action"].shape == (12, *SMALL["action"].shape)


def test_unreadable_latest_checkpoint_falls_back_and_spec_mismatch_refuses(tmp_path):
    with ServerProcess(*_args(tmp_path)) as server, ReplayClient(server.target, timeout=60) as client:
        client.insert(batch_of(range(7), SMALL))
        client.checkpoint()
    table_dir = tmp_path / "ckpt" / "replay"
    (table_dir / "ckpt-0000000099.npz").write_bytes(b"not a zip")
    with ServerProcess(*_args(tmp_path)) as server, ReplayClient(server.target, timeout=60) as client:
        assert client.info().inserts == 7
    assert (table_dir / "ckpt-0000000099.npz.corrupt").exists()

    other = SMALL.to_dicts()
    other[0]["shape"] = [9, 9]
    (tmp_path / "other.json").write_text(json.dumps(other))
    result = run_cli("--port", "0", "--spec", str(tmp_path / "other.json"), "--checkpoint-dir", str(tmp_path / "ckpt"))
    assert result.returncode == 2 and "differs" in result.stderr


def test_an_older_server_on_the_same_directory_is_fenced_and_loses_nothing_of_the_newer(tmp_path):
    """Split brain: an old replay still running (after a partition) beside its replacement, both
    on one checkpoint directory. Before the fence both wrote and pruned checkpoints: the old
    one's file, numbered after the new one's, was what the next restore read, and the new
    server's acknowledged inserts were gone for good."""
    import grpc

    with ServerProcess(*_args(tmp_path)) as old, ReplayClient(old.target, timeout=60) as to_old:
        to_old.insert(batch_of(range(0, 10), SMALL))
        to_old.checkpoint()
        with ServerProcess(*_args(tmp_path)) as new, ReplayClient(new.target, timeout=60) as to_new:
            assert to_new.info().size == 10  # restored the old one's checkpoint
            to_new.insert(batch_of(range(10, 20), SMALL))
            kept = to_new.checkpoint().last_checkpoint_path
            to_old.insert(batch_of(range(100, 110), SMALL))  # a stale writer still reaches the old one
            with pytest.raises(grpc.RpcError) as refused:
                to_old.checkpoint()
            assert refused.value.code() == grpc.StatusCode.FAILED_PRECONDITION
            assert "newer replay server" in refused.value.details()
            with pytest.raises(grpc.RpcError) as moved:  # and it sends writers on to the newer one
                to_old.insert(batch_of(range(110, 112), SMALL))
            assert moved.value.code() == grpc.StatusCode.UNAVAILABLE and "epoch" in moved.value.details()
            assert to_old.info().size == 20  # still serving: its table is untouched
            assert new.kill() == -signal.SIGKILL
    files = sorted(p.name for p in (tmp_path / "ckpt").rglob("ckpt-*.npz"))
    assert kept.endswith(files[-1]), (kept, files)  # the old server neither wrote nor pruned one
    with ServerProcess(*_args(tmp_path)) as third, ReplayClient(third.target, timeout=60) as client:
        assert client.info().size == 20
        assert set(_contents(client, 20)) == set(range(20))  # the newer server's inserts, none of the old's


def test_failing_checkpoints_are_said_in_seconds_and_a_stop_without_its_final_one_says_so(tmp_path):
    """Before: a failing checkpoint loop was one log line per attempt, Info said nothing, and a
    writer held back on durability timed out after its whole timeout (an hour for the actors)
    with no word of why; a failed final checkpoint at stop was only logged."""
    import shutil
    import time

    with ServerProcess(*_args(tmp_path, "--checkpoint-interval", "0.3")) as server, \
            ReplayClient(server.target, timeout=60) as client:
        client.insert(batch_of(range(0, 4), SMALL))
        wait_for(lambda: client.info().checkpoints >= 1, what="the first checkpoint", show=server.tail)
        table_dir = tmp_path / "ckpt" / client.info().name
        shutil.rmtree(table_dir)
        table_dir.write_text("a file where the table's directory was")  # every later write fails
        client.insert(batch_of(range(4, 8), SMALL))
        broke = time.monotonic()
        info = wait_for(lambda: (i := client.info()).checkpoint_error and i, timeout=30,
                        what="Info's checkpoint_error", show=server.tail)
        assert time.monotonic() - broke < 10  # seconds, not the writers' timeout
        assert "FileExistsError" in info.checkpoint_error and info.checkpoint_failures >= 1
        # A writer held back on durability learns why in seconds, not at its timeout.
        import threading

        writer = client.writer(max_unconfirmed_bytes=1, timeout=120.0)
        writer.append_batch(batch_of(range(8, 10), SMALL))
        writer.flush()  # acknowledged, and (checkpoints failing) never durable: the next one waits
        held = threading.Thread(target=writer.append_batch, args=(batch_of(range(10, 12), SMALL),), daemon=True)
        held.start()
        waited = time.monotonic()
        wait_for(lambda: writer.checkpoint_error, timeout=30, what="the writer to hear the checkpoint error",
                 show=server.tail)
        assert writer.checkpoint_error.startswith("FileExistsError") and time.monotonic() - waited < 10
        assert held.is_alive()  # still held back: nothing it sent is durable
        table_dir.unlink()  # the disk is fixed: the next checkpoint succeeds, the error clears, it goes on
        wait_for(lambda: not client.info().checkpoint_error, timeout=30, what="the error to clear",
                 show=server.tail)
        held.join(60)
        assert not held.is_alive()
        writer.close()
        client.insert(batch_of(range(20, 22), SMALL))
        shutil.rmtree(table_dir)
        table_dir.write_text("broken again, for the final checkpoint")
        server.stop()
    assert "WITHOUT its final checkpoint" in server.output, server.tail()
