"""The fast codecs speak plain protobuf: what they write the generated classes read, and
what any protobuf encoder writes they read; garbage raises WireError and nothing else."""
import numpy as np
import pytest
from replaytest_utils import PAPER, SMALL, batch_of, check_batch

from services.proto_gen.decadqn.v1 import replay_pb2
from services.replay.messages import decode_insert, decode_sample, encode_insert, encode_sample
from services.replay.tensors import fill_map, from_map, from_tensor
from services.replay.wire import WireError, len_prefix, tag, varint


def _rows(batch):
    return [(n, a.dtype.name, a.shape, [a.tobytes()], a.nbytes) for n, a in batch.items()]


def test_encoded_insert_parses_with_generated_classes():
    batch = batch_of(range(3))
    data = encode_insert("t1", batch, SMALL.to_proto(), timeout_ms=1234)
    msg = replay_pb2.InsertRequest.FromString(data)
    assert msg.table == "t1" and msg.timeout_ms == 1234 and len(msg.spec.fields) == len(SMALL.fields)
    decoded = from_map(msg.fields)
    assert decoded.keys() == batch.keys()
    for name in batch:
        np.testing.assert_array_equal(decoded[name], batch[name])
        assert decoded[name].dtype == batch[name].dtype


def test_generated_insert_decodes_with_fast_codec():
    batch = batch_of(range(2))
    msg = replay_pb2.InsertRequest(table="x", timeout_ms=7)
    fill_map(msg.fields, batch)
    PAPER.to_proto(msg.spec)
    out = decode_insert(msg.SerializeToString())
    assert out.table == "x" and out.timeout_ms == 7 and out.spec == PAPER.to_proto()
    for name, tensor in out.fields.items():
        np.testing.assert_array_equal(from_tensor(tensor, name), batch[name])


def test_unpacked_shape_unknown_fields_and_any_order_are_accepted():
    data = np.arange(6, dtype=np.int32)
    tensor = (tag(3, 2) + varint(data.nbytes) + data.tobytes()       # data before dtype and shape
              + len_prefix(1, 5) + b"int32"
              + tag(2, 0) + varint(2) + tag(2, 0) + varint(3)          # shape unpacked: 2, 3
              + tag(9, 0) + varint(99))                                # an unknown field
    entry = len_prefix(2, len(tensor)) + tensor + len_prefix(1, 1) + b"a"  # value before key
    msg = len_prefix(2, len(entry)) + entry + tag(15, 5) + b"\0\0\0\0" + len_prefix(1, 1) + b"t"
    out = decode_insert(msg)
    assert out.table == "t"
    np.testing.assert_array_equal(from_tensor(out.fields["a"]), data.reshape(2, 3))
    assert replay_pb2.InsertRequest.FromString(msg).fields["a"].shape == [2, 3]


def test_sample_response_roundtrip_both_ways_and_alignment():
    batch = batch_of(range(5))
    keys = np.array([4, 0, 2, 1, 3])
    data = encode_sample(_rows(batch), keys, table_size=10)
    msg = replay_pb2.SampleResponse.FromString(data)
    assert list(msg.keys) == keys.tolist() and msg.table_size == 10
    arrays, got_keys, size = decode_sample(data)
    assert size == 10 and got_keys.tolist() == keys.tolist()
    assert check_batch(arrays) == list(range(5))
    assert all(a.flags.aligned for a in arrays.values())  # padding puts data on 8-byte offsets
    generated = decode_sample(msg.SerializeToString())[0]
    for name in batch:
        np.testing.assert_array_equal(generated[name], batch[name])


def test_garbage_raises_only_wire_errors():
    rng = np.random.default_rng(0)
    good = encode_insert("t", batch_of([1], SMALL))
    outcomes = {"ok": 0, "error": 0}
    for i in range(3000):
        data = bytearray(good)
        kind = i % 3
        if kind == 0:
            data = data[: rng.integers(0, len(data))]
        elif kind == 1:
            for pos in rng.integers(0, len(data), 4):
                data[pos] = rng.integers(0, 256)
        else:
            data = bytearray(rng.bytes(int(rng.integers(1, 200))))
        try:
            decode_insert(bytes(data))
            outcomes["ok"] += 1
        except WireError:
            outcomes["error"] += 1
    assert outcomes["error"] > 1000  # most damage is detected at this level; the rest by validation


def test_overlong_varint_and_length_past_end():
    with pytest.raises(WireError):
        decode_insert(b"\x12" + b"\xff" * 11)
    with pytest.raises(WireError):
        decode_insert(len_prefix(2, 1000) + b"abc")


@pytest.mark.parametrize("nbytes", [0, 1, 7, 100, 127, 128, 129, 16_383, 16_384, 16_390, 2_097_151, 2_097_152])
def test_entries_align_their_data_at_every_offset_and_length_boundary(nbytes):
    from services.replay.tensors import encode_entry
    data = bytes(range(256)) * (nbytes // 256 + 1)
    data = data[:nbytes]
    for offset in range(16):
        parts, end = encode_entry(1, "x" * (offset % 3 + 1), "uint8", (nbytes,), [data], nbytes, offset)
        assert (offset + len(parts[0])) % 8 == 0
        encoded = b"".join(parts)
        assert end == offset + len(encoded)
        msg = replay_pb2.SampleResponse.FromString(encoded)
        (tensor,) = msg.fields.values()
        assert tensor.data == data and list(tensor.shape) == [nbytes]
