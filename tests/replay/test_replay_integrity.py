"""What a hostile or unlucky client can do to a replay table, against a real server on
127.0.0.1: decoding limits, the memory a spec-less table may allocate, two first inserts of
different specs at once, and resent inserts (exactly-once by idempotency key)."""
from __future__ import annotations

import os
from pathlib import Path
import socket
import subprocess
import sys
import threading
import tracemalloc

import grpc
import numpy as np
import pytest
from replaytest_utils import SMALL, batch_of, check_batch, make_sequence, raw_insert, status_of, wait_for

from services.proto_gen.decadqn.v1 import replay_pb2
from services.replay import server as server_mod
from services.replay.checkpoint import CheckpointError
from services.replay.client import ReplayClient, make_insert_request
from services.replay.messages import encode_insert
from services.replay.server import ReplayServer, ServerConfig, TableConfig
from services.replay.spec import FieldSpec, TableSpec
from services.replay.wire import len_prefix, varint


def _tensor_entry(name: str, dtype: str, packed_shape: bytes, data: bytes) -> bytes:
    dt = dtype.encode()
    tensor = (len_prefix(1, len(dt)) + dt + len_prefix(2, len(packed_shape)) + packed_shape
              + len_prefix(3, len(data)) + data)
    key = name.encode()
    entry = len_prefix(1, len(key)) + key + len_prefix(2, len(tensor)) + tensor
    return len_prefix(2, len(entry)) + entry


# -- decoding limits -------------------------------------------------------------------
def test_a_megabyte_of_packed_shape_is_refused_by_its_rank(serve):
    srv, target = serve()
    huge = varint(1) * (1 << 20)  # rank 1M: before the limit, a million varints decoded under the GIL
    request = _tensor_entry("obs", "uint8", huge, b"")
    channel, call = raw_insert(target)
    with channel:
        with pytest.raises(grpc.RpcError) as err:
            list(call(iter([request]), timeout=30))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "rank" in err.value.details(), err.value.details()
    client = ReplayClient(target)
    assert client.info().size == 0
    client.insert(batch_of([1], SMALL))  # still serving
    assert client.info().size == 1


def test_too_many_map_entries_and_spec_fields_are_refused(serve):
    srv, target = serve(tables=[TableConfig(max_size=64)])
    many = b"".join(_tensor_entry(f"f{i}", "uint8", varint(1), b"\0") for i in range(300))
    spec = replay_pb2.TableSpec()
    for i in range(300):
        spec.fields.add(name=f"f{i}", dtype="uint8", shape=[1])
    body = spec.SerializeToString()
    with_spec = _tensor_entry("f0", "uint8", varint(1), b"\0") + len_prefix(3, len(body)) + body
    deep_spec = replay_pb2.TableSpec()
    deep_spec.fields.add(name="f", dtype="uint8", shape=[1] * 40)
    body = deep_spec.SerializeToString()
    with_deep = _tensor_entry("f", "uint8", varint(1), b"\0") + len_prefix(3, len(body)) + body
    channel, call = raw_insert(target)
    with channel:
        for request, text in ((many, "entries"), (with_spec, "fields"), (with_deep, "rank")):
            with pytest.raises(grpc.RpcError) as err:
                list(call(iter([request]), timeout=30))
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert text in err.value.details(), err.value.details()
    client = ReplayClient(target)
    assert client.info().size == 0 and not client.info().spec.fields  # no spec was adopted


# -- memory budget ---------------------------------------------------------------------
def test_a_spec_less_table_cannot_allocate_past_the_memory_budget(serve):
    srv, target = serve(tables=[TableConfig(max_size=1000)], memory_budget_bytes=1 << 20)
    client = ReplayClient(target)
    big = {"x": np.zeros((1, 4096), np.uint8)}  # 1000 x 4 KiB = 3.9 MiB of ring
    code = status_of(lambda: client.insert(big))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED
    info = client.info()
    assert info.size == 0 and not info.spec.fields
    small = {"x": np.ones((1, 512), np.uint8)}  # 0.5 MiB fits
    client.insert(small)
    assert client.info().size == 1


def test_a_configured_table_over_the_budget_fails_at_start():
    with pytest.raises(ValueError, match="memory_budget_bytes"):
        ReplayServer(ServerConfig(tables=[TableConfig(max_size=10_000, spec=SMALL)], memory_budget_bytes=1 << 20))


# -- spec adoption ---------------------------------------------------------------------
def test_two_first_inserts_of_different_specs_cannot_both_be_stored(serve, monkeypatch):
    """A's insert is held after validation until B's insert of another spec is stored: A
    must then be refused, not written into B's ring (before: A saw the spec set, skipped
    adoption and its [1, 1] rows were broadcast into the [N, 4] buffer)."""
    srv, target = serve(tables=[TableConfig(max_size=16)])
    real, held, release = server_mod.validate_insert, threading.Event(), threading.Event()

    def validate(spec, tensors, max_sequences):
        out = real(spec, tensors, max_sequences)
        if spec["x"].shape == (1,):
            held.set()
            assert release.wait(60), "the test never released insert A"
        return out

    monkeypatch.setattr(server_mod, "validate_insert", validate)
    client = ReplayClient(target, retries=1)
    result = {}

    def insert_a():
        try:
            client.insert({"x": np.full((1, 1), 7, np.float32)})
            result["a"] = "stored"
        except grpc.RpcError as err:
            result["a"] = err.code()

    thread = threading.Thread(target=insert_a)
    thread.start()
    assert held.wait(60), "insert A never reached validation"
    client.insert({"x": np.zeros((1, 4), np.float32)})  # B: adopts [4]
    release.set()
    thread.join(60)
    assert result["a"] == grpc.StatusCode.INVALID_ARGUMENT
    assert client.info().size == 1
    batch = client.sample_batch(1)
    np.testing.assert_array_equal(batch["x"], np.zeros((1, 4), np.float32))


# -- exactly-once ----------------------------------------------------------------------
def test_a_resent_insert_is_stored_once_and_acknowledged_as_before(serve, tmp_path):
    srv, target = serve(checkpoint_dir=str(tmp_path))
    first = make_insert_request(batch_of([1, 2], SMALL), "replay", None, 5.0, ("writer-a", 1))
    second = make_insert_request(batch_of([3], SMALL), "replay", None, 5.0, ("writer-a", 2))
    channel, call = raw_insert(target)
    with channel:
        acks = list(call(iter([first, second, first, second]), timeout=30))
    assert [(a.first_key, a.count, a.duplicate) for a in acks] == [(0, 2, False), (2, 1, False),
                                                                     (0, 2, True), (2, 1, True)]
    client = ReplayClient(target)
    assert client.info().size == 3 and client.info().inserts == 3
    assert sorted(check_batch(client.sample_batch(3))) == [1, 2, 3]

    # Kept through a checkpoint: a server restored from it still knows writer-a's numbers.
    client.checkpoint()
    srv.stop(grace=1, checkpoint=False)
    again, target = serve(checkpoint_dir=str(tmp_path))
    channel, call = raw_insert(target)
    third = make_insert_request(batch_of([4], SMALL), "replay", None, 5.0, ("writer-a", 3))
    with channel:
        acks = list(call(iter([second, third]), timeout=30))
    assert [(a.first_key, a.duplicate) for a in acks] == [(2, True), (3, False)]
    info = ReplayClient(target).info()
    assert info.size == 4 and info.inserts == 4


def test_inserts_without_a_writer_id_stay_at_least_once(serve):
    srv, target = serve()
    plain = encode_insert("replay", batch_of([1], SMALL))
    channel, call = raw_insert(target)
    with channel:
        acks = list(call(iter([plain, plain]), timeout=30))
    assert [a.duplicate for a in acks] == [False, False]
    assert ReplayClient(target).info().size == 2


def test_the_writer_numbers_its_requests_so_its_resends_are_duplicates(serve):
    srv, target = serve()
    client = ReplayClient(target)
    with client.writer(batch_sequences=1) as writer:
        for uid in range(5):
            writer.append(make_sequence(uid, SMALL))
    assert client.info().size == 5 and writer.duplicates == 0
    # A resend of the writer's last request, by its key: a duplicate.
    wid = writer._numbering.writer_id
    again = make_insert_request(batch_of([4], SMALL), "replay", None, 5.0, (wid, 5))
    channel, call = raw_insert(target)
    with channel:
        (ack,) = list(call(iter([again]), timeout=30))
    assert ack.duplicate and ack.first_key == 4
    assert client.info().size == 5



# -- checkpoints that cannot be read -----------------------------------------------------
def _one_checkpoint(serve, tmp_path) -> Path:
    srv, target = serve(checkpoint_dir=str(tmp_path))
    ReplayClient(target).insert(batch_of([1, 2, 3], SMALL))
    path = Path(ReplayClient(target).checkpoint().last_checkpoint_path)
    srv.stop(grace=1, checkpoint=False)
    return path


def test_a_checkpoint_that_cannot_be_read_stops_the_server_and_is_not_set_aside(serve, tmp_path):
    good = _one_checkpoint(serve, tmp_path)
    unreadable = good.with_name("ckpt-0000000009.npz")
    unreadable.mkdir()  # reading it fails with an OSError, which says nothing about its bytes
    with pytest.raises(CheckpointError, match="cannot read"):
        ReplayServer(ServerConfig(tables=[TableConfig(max_size=64, spec=SMALL)], checkpoint_dir=str(tmp_path)))
    assert unreadable.is_dir() and not list(good.parent.glob("*.corrupt"))  # nothing set aside
    unreadable.rmdir()
    srv, target = serve(checkpoint_dir=str(tmp_path))
    assert ReplayClient(target).info().size == 3


def test_only_corrupt_checkpoints_stop_the_server_instead_of_an_empty_start(serve, tmp_path):
    good = _one_checkpoint(serve, tmp_path)
    good.write_bytes(b"not a zip")
    with pytest.raises(CheckpointError, match="all 1 checkpoints"):
        ReplayServer(ServerConfig(tables=[TableConfig(max_size=64, spec=SMALL)], checkpoint_dir=str(tmp_path)))
    assert good.with_suffix(".npz.corrupt").exists()


def test_temporaries_of_a_crashed_checkpoint_are_removed_at_start(serve, tmp_path):
    good = _one_checkpoint(serve, tmp_path)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = good.with_name(f".ckpt-0000000002.npz.tmp-{int(dead.stdout)}")
    stale.write_bytes(b"\0" * 1000)
    alive = good.with_name(f".ckpt-0000000003.npz.tmp-{os.getppid()}")  # a live process's: not ours to remove
    alive.write_bytes(b"\0")
    srv, target = serve(checkpoint_dir=str(tmp_path))
    assert not stale.exists() and alive.exists()
    assert ReplayClient(target).info().size == 3


# -- concurrent streams --------------------------------------------------------------------
def test_more_writer_streams_than_server_slots_all_land(serve):
    """Each stream holds a server slot for its life. Before: the writers beyond the slots got
    RESOURCE_EXHAUSTED ("Concurrent RPC limit exceeded") and nothing retried it."""
    srv, target = serve(workers=3)
    errors, done = [], []

    def write(w: int) -> None:
        try:
            client = ReplayClient(target, retries=12)
            with client.writer(batch_sequences=1) as writer:
                for k in range(3):
                    writer.append(make_sequence(100 * w + k, SMALL))
            done.append(w)
        except Exception as err:  # noqa: BLE001 - collected for the assertion
            errors.append(f"writer {w}: {err!r}")

    threads = [threading.Thread(target=write, args=(w,)) for w in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    assert sorted(done) == list(range(8))
    assert ReplayClient(target).info().size == 24


def _actor_streams_at_once(workers: int | None, n: int) -> tuple[list[str], int]:
    """n actor-like writers against the replay server a run of n actors builds
    (replay_host.server_config), each holding its stream open until every writer has tried,
    with the learner's sampler streaming beside them; clients do not retry, so only the
    server's size decides. `workers` replaces the run's size. (errors, sequences stored)"""
    import dataclasses

    from decadqn_core import config as C
    from services.roles import replay_host

    root = Path(__file__).resolve().parents[2]
    cfg = C.load(root / "configs/smoke/matrix_climb.yaml", [f"services.num_actors={n}", "train.buffer_size=1000",
                                                             "train.learning_starts=0"])
    config = replay_host.server_config(cfg, SMALL, host="127.0.0.1", port=0, token=None, checkpoint_dir=None)
    if workers is not None:
        config = dataclasses.replace(config, workers=workers)
    srv = ReplayServer(config)
    target = f"127.0.0.1:{srv.start()}"
    errors, lock, tried, all_tried = [], threading.Lock(), [0], threading.Event()

    def tried_once() -> None:
        with lock:
            tried[0] += 1
            if tried[0] == n:
                all_tried.set()

    def actor(w: int) -> None:
        try:
            with ReplayClient(target, retries=0, timeout=60).writer(batch_sequences=1) as writer:
                try:
                    writer.append(make_sequence(100 * w, SMALL))
                    writer.flush()
                finally:
                    tried_once()
                assert all_tried.wait(120), "not every writer tried"
                writer.append(make_sequence(100 * w + 1, SMALL))
        except Exception as err:  # noqa: BLE001 - collected for the assertion
            errors.append(f"writer {w}: {err!r}"[:300])

    stop = threading.Event()

    def learner() -> None:
        try:
            with ReplayClient(target, retries=0).sample(32, timeout=float("inf")) as batches:
                for _ in batches:
                    if stop.is_set():
                        return
        except Exception as err:  # noqa: BLE001 - collected for the assertion
            errors.append(f"sampler: {err!r}"[:300])

    sampler = threading.Thread(target=learner, daemon=True)
    sampler.start()
    threads = [threading.Thread(target=actor, args=(w,)) for w in range(n)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(180)
        assert not any(t.is_alive() for t in threads), "a writer is still running after 180 s"
        # A copy: the sampler's stream ends with the server below, which is not an error.
        return list(errors), ReplayClient(target).info().inserts
    finally:
        stop.set()
        srv.stop(grace=1, checkpoint=False)
        sampler.join(30)


def test_a_run_with_more_actors_than_the_old_limit_serves_every_stream_at_once():
    """Before: maximum_concurrent_rpcs was 64 whatever the run, each stream holds a slot for
    its life, and the 64th actor's stream got RESOURCE_EXHAUSTED. 80 actors' streams and the
    learner's, all open at once, against the server the run sizes, without any retry."""
    errors, stored = _actor_streams_at_once(None, 80)
    assert not errors, errors
    assert stored == 160
    # The old size under the same load: streams beyond its slots are refused.
    errors, stored = _actor_streams_at_once(64, 80)
    assert errors and all("RESOURCE_EXHAUSTED" in e for e in errors), errors
    assert stored < 160


def test_a_run_sizes_its_servers_for_its_actors():
    from services import run_config as RC

    sc = RC.ServicesConfig(num_actors=100)
    assert RC.replay_workers(sc) >= 2 * 100 + 1  # a stream per actor, twice while reconnecting, the learner's
    assert RC.params_workers(sc) >= 100 + 1


# -- restore ---------------------------------------------------------------------------------
def test_restore_streams_into_the_ring_without_a_second_copy(serve, tmp_path):
    """Before: every field was read whole (np.load) while the ring was allocated, twice the
    table's memory at start; a table of half the machine could not be restored."""
    spec = TableSpec((FieldSpec("x", "uint8", (64 << 10,)),))
    rows = 768  # a 48 MiB ring
    tables = [TableConfig(max_size=rows, spec=spec)]
    srv, target = serve(tables=tables, checkpoint_dir=str(tmp_path))
    client = ReplayClient(target)
    for start in range(0, rows, 32):
        client.insert({"x": np.full((32, 64 << 10), start // 32, np.uint8)})
    client.checkpoint()
    srv.stop(grace=1, checkpoint=False)
    ring = rows * (64 << 10)
    tracemalloc.start()
    try:
        restored = ReplayServer(ServerConfig(tables=tables, checkpoint_dir=str(tmp_path)))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 1.6 * ring, f"restore peaked at {peak / ring:.2f}x the ring"
    table = restored.tables["replay"]
    assert table.size == rows and table.limiter.inserts == rows
    batch = table.sample(rows)[0]["x"]
    assert sorted(set(batch[:, 0].tolist())) == list(range(rows // 32))


def _listen_on(port: int, timeout: float = 120.0) -> socket.socket:
    """A socket listening on 127.0.0.1:port once a stopped server has let go of it. The stop
    returns before the kernel is done with the port: SO_REUSEADDR passes its connections in
    TIME_WAIT, and a listener that is still closing is waited for. (Without SO_REUSEPORT, which
    gRPC binds with, the port stays taken for a new server.)"""
    last = {}

    def bound():
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
            sock.listen()
            return sock
        except OSError as err:
            sock.close()
            last["error"] = err
            return None

    return wait_for(bound, timeout, what=f"port {port} to be free after the server stopped",
                    show=lambda: f"last bind error: {last.get('error')!r}")


def test_a_taken_port_rebinds_without_restoring_again(serve, tmp_path):
    srv, target = serve(checkpoint_dir=str(tmp_path))
    ReplayClient(target).insert(batch_of([1, 2], SMALL))
    ReplayClient(target).checkpoint()
    port = srv.port
    srv.stop(grace=1, checkpoint=False)
    holder = _listen_on(port)
    try:
        again = ReplayServer(ServerConfig(port=port, tables=[TableConfig(max_size=64, spec=SMALL)],
                                          checkpoint_dir=str(tmp_path)))
        restores = again.tables["replay"].limiter.inserts
        new_port = again.start(any_port_if_taken=True)
        try:
            assert new_port != port and restores == 2
            assert ReplayClient(f"127.0.0.1:{new_port}").info().size == 2
        finally:
            again.stop(grace=1, checkpoint=False)
    finally:
        holder.close()


# -- checkpoints while inserting ---------------------------------------------------------------
def test_inserts_go_on_while_a_checkpoint_is_written_and_it_keeps_one_state(serve, tmp_path, monkeypatch):
    """The checkpoint is held after its first field is written; inserts into the full table
    (overwriting the oldest rows the checkpoint has yet to write in other fields) must
    complete meanwhile. Before: they waited for the whole write. The file must still hold
    the table as it was when the checkpoint began."""
    from services.replay import checkpoint as ck

    srv, target = serve(tables=[TableConfig(max_size=8, spec=SMALL)], checkpoint_dir=str(tmp_path))
    client = ReplayClient(target, timeout=60)
    client.insert(batch_of(range(8), SMALL))  # full: the next inserts overwrite uids 0, 1, ...
    real, held, release = ck._write_npy, threading.Event(), threading.Event()

    def write_npy(zf, name, *args):
        real(zf, name, *args)
        if not held.is_set():
            held.set()
            assert release.wait(60), "the test never released the checkpoint"

    monkeypatch.setattr(ck, "_write_npy", write_npy)
    result = {}
    saving = threading.Thread(target=lambda: result.update(info=client.checkpoint()))
    saving.start()
    assert held.wait(60), "the checkpoint never started writing"
    inserted = threading.Thread(target=lambda: result.update(keys=client.insert(batch_of([100, 101, 102], SMALL))))
    inserted.start()
    inserted.join(30)
    done_meanwhile = not inserted.is_alive()
    release.set()
    saving.join(60)
    inserted.join(60)
    assert done_meanwhile, "the insert waited for the checkpoint"
    assert list(result["keys"]) == [8, 9, 10]
    meta, _spec, arrays = ck.load(result["info"].last_checkpoint_path)
    assert meta["inserts"] == 8 and meta["size"] == 8
    assert check_batch(arrays) == list(range(8))  # every field as it was, none torn by the inserts
    assert sorted(check_batch(client.sample_batch(8))) == [3, 4, 5, 6, 7, 100, 101, 102]
