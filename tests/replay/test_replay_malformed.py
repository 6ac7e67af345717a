"""Over a thousand malformed inserts: each gets the right status, naming the field where
there is one; the server keeps serving and its buffer is untouched."""
from concurrent.futures import ThreadPoolExecutor
import urllib.request

import grpc
import numpy as np
import pytest
from replaytest_utils import SMALL, ServerProcess, batch_of, check_batch, free_port, spec_file

from services.proto_gen.decadqn.v1 import replay_pb2
from services.replay.client import ReplayClient
from services.replay.spec import TableSpec
from services.replay.tensors import DTYPES, fill_map

INVALID, TOO_BIG, NOT_FOUND = (grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.RESOURCE_EXHAUSTED,
                               grpc.StatusCode.NOT_FOUND)
MAX_SEQUENCES, MAX_BYTES = 64, 1 << 20


def _request(batch, table="replay") -> replay_pb2.InsertRequest:
    msg = replay_pb2.InsertRequest(table=table)
    fill_map(msg.fields, batch)
    return msg


def _cases():
    """(serialized InsertRequest, expected code, text the error must contain)."""
    rng = np.random.default_rng(0)
    base = batch_of([10_000, 10_001], SMALL)
    cases = []

    def add(msg, code, text):
        cases.append((msg.SerializeToString() if not isinstance(msg, bytes) else msg, code, text))

    def mutated(name, **change):
        msg = _request(base)
        t = msg.fields[name]
        for attr, value in change.items():
            if attr == "shape":
                t.shape[:] = value
            else:
                setattr(t, attr, value)
        return msg

    for f in SMALL.fields:
        a = base[f.name]
        for dtype in sorted(DTYPES - {f.dtype}):                      # wrong dtype, consistent bytes
            with np.errstate(all="ignore"):
                data = a.astype(dtype).tobytes()
            add(mutated(f.name, dtype=dtype, data=data), INVALID, f.name)
        shapes = [(2, *f.shape, 1), (2,) + tuple(d + 1 for d in f.shape), (3, *f.shape), (1, *f.shape), ()]
        if f.shape:
            shapes += [(2, *f.shape[:-1]), (2, *f.shape[1:], f.shape[0])] if len(f.shape) > 1 else [(2,)]
        for shape in [s for s in shapes if s != (2, *f.shape)]:       # wrong shape, bytes to match it
            n = int(np.prod(shape)) if shape else 1
            data = np.resize(a.reshape(-1), n).astype(f.dtype).tobytes()
            add(mutated(f.name, shape=shape, data=data), INVALID, f.name)
        raw = a.tobytes()
        for data in (raw[:-1], raw[: len(raw) // 2], b"", raw + b"\0", raw * 2):   # truncated / extra bytes
            add(mutated(f.name, data=data), INVALID, f.name)
        msg = _request(base)                                          # missing field
        del msg.fields[f.name]
        add(msg, INVALID, f.name)
        add(mutated(f.name, shape=(2, *(-1 for _ in f.shape)) if f.shape else (-2,)), INVALID, f.name)
        for bogus in ("float128", "object", "", "<f4", "U8", "complex64"):
            add(mutated(f.name, dtype=bogus), INVALID, f.name)
        empty = {n: x[:0] for n, x in base.items()}
        add(_request(empty), INVALID, "at least one")

    for i in range(30):                                               # unknown fields
        batch = dict(base)
        batch[f"extra_{i}"] = np.zeros((2, 3), np.float32)
        add(_request(batch), INVALID, f"extra_{i}")

    for name in ("reward", "h0_agents", "h0_critic", "state"):        # non-finite floats
        for value in (np.nan, np.inf, -np.inf):
            for _ in range(8):
                batch = {n: x.copy() for n, x in base.items()}
                flat = batch[name].reshape(-1)
                flat[rng.integers(0, flat.size)] = value
                add(_request(batch), INVALID, name)

    for value in (-1, 6, 7, 100, -(2**31), 2**31 - 1):                # actions outside [0, 6)
        for _ in range(6):
            batch = {n: x.copy() for n, x in base.items()}
            flat = batch["action"].reshape(-1)
            flat[rng.integers(0, flat.size)] = value
            add(_request(batch), INVALID, "action")
    for value in (-1, -(2**31)):
        batch = {n: x.copy() for n, x in base.items()}
        batch["param_version"][1] = value
        add(_request(batch), INVALID, "param_version")

    for name in ("avail", "terminated", "truncated", "first", "valid"):  # bools that are not 0/1
        for value in (2, 3, 128, 255):
            for _ in range(5):
                msg = _request(base)
                data = bytearray(msg.fields[name].data)
                data[rng.integers(0, len(data))] = value
                msg.fields[name].data = bytes(data)
                add(msg, INVALID, name)

    for k in (MAX_SEQUENCES + 1, 1000, 2**40):                        # too many sequences
        msg = _request(base)
        for t in msg.fields.values():
            t.shape[0] = k
        add(msg, TOO_BIG, "limit")
    for size in (MAX_BYTES + 1, 3 * MAX_BYTES):                        # message over the gRPC limit
        msg = _request(base)
        msg.fields["obs"].data = bytes(size)
        add(msg, TOO_BIG, "")

    for i in range(20):                                               # no such table
        add(_request(base, table=f"nope{i}"), NOT_FOUND, f"nope{i}")

    spec = SMALL.to_dicts()
    spec[2]["high"] = 99
    msg = _request(base)
    TableSpec.from_dicts(spec).to_proto(msg.spec)
    add(msg, INVALID, "differs")

    good = _request(base).SerializeToString()
    for cut in sorted(set(rng.integers(1, len(good), 400).tolist())):  # truncated on the wire
        add(good[:cut], INVALID, "")
    for i in range(50):                                               # bytes that are no message
        add(b"\xff" * (i + 1), INVALID, "")
    return cases


@pytest.mark.subprocess  # a replay server process (ServerProcess)
@pytest.mark.timeout(900)
def test_malformed_inserts_are_rejected_and_change_nothing(tmp_path):
    cases = _cases()
    assert len(cases) >= 1000
    metrics_port = free_port()
    with ServerProcess("--spec", spec_file(tmp_path, SMALL), "--max-size", "50",
                       "--max-insert-sequences", str(MAX_SEQUENCES), "--max-message-bytes", str(MAX_BYTES),
                       "--metrics-port", str(metrics_port), "--log-level", "ERROR") as server, \
            ReplayClient(server.target, timeout=60) as client:
        client.insert(batch_of(range(20), SMALL))

        def snapshot():
            batch = client.sample_batch(20, with_keys=True)
            keys = batch.pop("_key")
            order = np.argsort(keys)
            assert sorted(check_batch(batch)) == list(range(20))
            return keys[order], {n: a[order] for n, a in batch.items()}

        keys_before, contents_before = snapshot()
        info_before = client.info()

        channel = grpc.insecure_channel(server.target)
        insert = channel.stream_stream("/decadqn.v1.ReplayService/Insert")

        def send(case):
            data, _, _ = case
            try:
                list(insert(iter([data]), timeout=60))  # each is refused at once; generous for load
            except grpc.RpcError as err:
                return err.code(), err.details() or ""
            return grpc.StatusCode.OK, ""

        with ThreadPoolExecutor(4) as pool:
            results = list(pool.map(send, cases))
        wrong = [(expected, text, got) for (_, expected, text), got in zip(cases, results)
                 if got[0] != expected or text not in got[1]]
        assert not wrong, f"{len(wrong)} of {len(cases)} wrong, e.g. {wrong[:5]}"

        assert server.proc.poll() is None
        info_after = client.info()
        assert info_after == info_before  # sizes, counters, bytes, rate limiter, spec
        keys_after, contents_after = snapshot()
        np.testing.assert_array_equal(keys_after, keys_before)
        for name in contents_before:
            np.testing.assert_array_equal(contents_after[name], contents_before[name])

        # Every rejection the service itself made is counted by reason (oversize messages
        # are refused by gRPC before the service sees them).
        text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=60).read().decode()
        rejected = sum(float(line.split()[-1]) for line in text.splitlines()
                       if line.startswith("decadqn_replay_rejected_requests_total{"))
        oversize = sum(1 for (data, code, text) in cases if code == TOO_BIG and text == "")
        assert rejected == len(cases) - oversize
        for reason in ("dtype", "shape", "byte_length", "missing_field", "unknown_field", "non_finite",
                       "out_of_range", "bool", "too_large", "unknown_table", "malformed", "spec_mismatch"):
            assert f'reason="{reason}"' in text, reason
        channel.close()


@pytest.mark.subprocess
@pytest.mark.timeout(600)
def test_bad_sample_requests_are_refused(tmp_path):
    with ServerProcess("--spec", spec_file(tmp_path, SMALL), "--max-batch-size", "100",
                       "--max-message-bytes", str(20 * SMALL.sequence_nbytes), "--log-level", "ERROR") as server, \
            ReplayClient(server.target, timeout=60, max_message_bytes=MAX_BYTES) as client:
        client.insert(batch_of(range(5), SMALL))
        for batch_size in (101, 50):                      # over --max-batch-size; over the message limit
            with pytest.raises(grpc.RpcError) as err:
                client.sample_batch(batch_size)
            assert err.value.code() == TOO_BIG, batch_size
        with pytest.raises(grpc.RpcError) as err:
            client.sample_batch(2, table="elsewhere")
        assert err.value.code() == NOT_FOUND
        channel = grpc.insecure_channel(server.target)
        sample = channel.unary_stream("/decadqn.v1.ReplayService/Sample")
        for request in (b"\xff\xff", replay_pb2.SampleRequest(batch_size=0).SerializeToString()):
            with pytest.raises(grpc.RpcError) as err:
                list(sample(request, timeout=60))
            assert err.value.code() == INVALID
        channel.close()
        assert client.info().samples == 0
        assert len(client.sample_batch(5)["action"]) == 5  # still serving
