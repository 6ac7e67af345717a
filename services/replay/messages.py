"""Fast codecs of the two bulk messages, InsertRequest and SampleResponse (see wire.py).

Byte-compatible with replay.proto: tests check both directions against the generated
classes. Decoders accept any valid encoding (field order, packed or unpacked integers,
unknown fields); malformed bytes raise WireError, which the server answers with
INVALID_ARGUMENT.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from google.protobuf.message import DecodeError
import numpy as np

from services.proto_gen.decadqn.v1 import replay_pb2
from services.replay.tensors import MAX_RANK, TensorView, decode_entry, encode_arrays, encode_entry, from_tensor
from services.replay.wire import LEN, VARINT, WireError, expect, fields, len_prefix, read_int64s, read_str, tag, varint

SERVICE_NAME = "decadqn.v1.ReplayService"
DEFAULT_TABLE = "replay"  # what an empty table name in a request means
# A sequence has a dozen fields; the cap keeps a hostile map from costing the server its GIL.
MAX_FIELDS = 256
MAX_SPEC_BYTES = 64 * 1024


@dataclass
class InsertMessage:
    """A decoded InsertRequest; tensors are views into the received bytes."""
    table: str = ""
    fields: dict[str, TensorView] = field(default_factory=dict)
    spec: replay_pb2.TableSpec | None = None
    timeout_ms: int = 0
    writer_id: str = ""
    sequence_number: int = 0


MAX_WRITER_ID = 128


def encode_insert(table: str, batch: Mapping[str, np.ndarray], spec: replay_pb2.TableSpec | None = None,
                  timeout_ms: int = 0, writer_id: str = "", sequence_number: int = 0) -> bytes:
    name = table.encode()
    head = len_prefix(1, len(name)) + name if name else b""
    parts, _ = encode_arrays(2, batch, len(head))
    tail = []
    if spec is not None:
        body = spec.SerializeToString()
        tail.append(len_prefix(3, len(body)) + body)
    if timeout_ms:
        tail.append(tag(4, VARINT) + varint(timeout_ms))
    if writer_id:
        wid = writer_id.encode()
        tail.append(len_prefix(5, len(wid)) + wid)
    if sequence_number:
        tail.append(tag(6, VARINT) + varint(sequence_number))
    return b"".join([head, *parts, *tail])


def decode_insert(data: bytes) -> InsertMessage:
    buf = memoryview(data)
    msg = InsertMessage()
    spec_bytes = 0
    for number, wire_type, a, b in fields(buf, 0, len(buf)):
        if number == 1:
            expect(number, wire_type, LEN, "InsertRequest.table")
            msg.table = read_str(buf, a, b, "InsertRequest.table")
        elif number == 2:
            expect(number, wire_type, LEN, "InsertRequest.fields")
            key, value = decode_entry(buf, a, b)
            msg.fields[key] = value  # a repeated key replaces the earlier one, as in protobuf
            if len(msg.fields) > MAX_FIELDS:
                raise WireError(f"InsertRequest.fields: more than {MAX_FIELDS} entries")
        elif number == 3:
            expect(number, wire_type, LEN, "InsertRequest.spec")
            spec_bytes += b - a
            if spec_bytes > MAX_SPEC_BYTES:
                raise WireError(f"InsertRequest.spec: more than {MAX_SPEC_BYTES} bytes")
            if msg.spec is None:
                msg.spec = replay_pb2.TableSpec()
            try:  # a message field repeated on the wire merges, as in protobuf
                msg.spec.MergeFromString(bytes(buf[a:b]))
            except DecodeError as err:
                raise WireError(f"InsertRequest.spec: {err}") from err
            if len(msg.spec.fields) > MAX_FIELDS:
                raise WireError(f"InsertRequest.spec: more than {MAX_FIELDS} fields")
            if any(len(f.shape) > MAX_RANK for f in msg.spec.fields):
                raise WireError(f"InsertRequest.spec: a field of rank above {MAX_RANK}")
        elif number == 4:
            expect(number, wire_type, VARINT, "InsertRequest.timeout_ms")
            msg.timeout_ms = a & 0xFFFFFFFF
        elif number == 5:
            expect(number, wire_type, LEN, "InsertRequest.writer_id")
            if b - a > MAX_WRITER_ID:
                raise WireError(f"InsertRequest.writer_id: more than {MAX_WRITER_ID} bytes")
            msg.writer_id = read_str(buf, a, b, "InsertRequest.writer_id")
        elif number == 6:
            expect(number, wire_type, VARINT, "InsertRequest.sequence_number")
            msg.sequence_number = a
    return msg


def encode_sample(rows: Sequence[tuple[str, str, tuple[int, ...], list, int]], keys: np.ndarray,
                  table_size: int) -> bytes:
    """A SampleResponse from per-field (name, dtype, shape, chunks, nbytes): the chunks,
    typically one row of the ring buffer per sampled sequence, are copied once, by the join."""
    parts, offset = [], 0
    for name, dtype, shape, chunks, nbytes in rows:
        entry, offset = encode_entry(1, name, dtype, shape, chunks, nbytes, offset)
        parts += entry
    packed = b"".join(varint(int(k)) for k in keys)
    parts.append(len_prefix(2, len(packed)) + packed)
    if table_size:
        parts.append(tag(3, VARINT) + varint(table_size))
    return b"".join(parts)


def decode_sample(data: bytes) -> tuple[dict[str, np.ndarray], np.ndarray, int]:
    """SampleResponse bytes -> (read-only arrays [B, ...] viewing `data`, keys, table_size)."""
    buf = memoryview(data)
    arrays: dict[str, np.ndarray] = {}
    keys: list[int] = []
    table_size = 0
    for number, wire_type, a, b in fields(buf, 0, len(buf)):
        if number == 1:
            expect(number, wire_type, LEN, "SampleResponse.fields")
            name, tensor = decode_entry(buf, a, b)
            arrays[name] = from_tensor(tensor, name)
        elif number == 2:
            keys += read_int64s(buf, wire_type, a, b, signed=False)
        elif number == 3:
            expect(number, wire_type, VARINT, "SampleResponse.table_size")
            table_size = a
    return arrays, np.asarray(keys, dtype=np.int64), table_size
