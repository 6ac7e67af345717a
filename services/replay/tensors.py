"""numpy <-> decadqn.v1.Tensor, the one conversion used by servers and clients alike.

Two forms of the same message: generated protobuf objects (fill / to_tensor), and the
wire level used on the hot paths, where encoding joins headers with the arrays' own
buffers and decoding yields TensorViews over the received bytes. Either way decoding
(from_tensor) is zero-copy np.frombuffer, so arrays are read-only views: copy to write.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
import functools
import math

import numpy as np

from services.proto_gen.decadqn.v1 import tensor_pb2
from services.replay.wire import LEN, WireError, expect, fields, len_prefix, read_int64s, read_str, varint

# Fixed-size little-endian numeric types: anything else (object, strings, datetimes,
# complex) has no place in a sequence and no unambiguous byte layout.
DTYPES = frozenset({
    "bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
    "float16", "float32", "float64",
})
_ALIGN = 8
# Decoding limits: a tensor's rank and a message's number of fields are small in any real
# sequence, while an unbounded packed shape costs the server seconds of GIL per megabyte.
MAX_RANK = 32


class TensorError(ValueError):
    """A tensor whose bytes cannot be read as the array it claims to be."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


class TensorView:
    """A decoded Tensor whose data is a memoryview into the message it came from. Has the
    attributes of tensor_pb2.Tensor, so everything that reads tensors takes either."""

    __slots__ = ("dtype", "shape", "data")

    def __init__(self, dtype: str = "", shape: Sequence[int] = (), data=b""):
        self.dtype, self.shape, self.data = dtype, tuple(shape), data


_LITTLE = {name: np.dtype(name).newbyteorder("<") for name in DTYPES}


def dtype_of(name: str) -> np.dtype:
    try:
        return _LITTLE[name]
    except KeyError:
        raise TensorError("dtype", f"unsupported dtype {name!r}; expected one of {sorted(DTYPES)}") from None


def _little_endian(array) -> np.ndarray:
    array = np.asarray(array)
    if array.dtype.name not in DTYPES:
        raise TensorError("dtype", f"cannot send dtype {array.dtype}; expected one of {sorted(DTYPES)}")
    return np.ascontiguousarray(array, dtype=array.dtype.newbyteorder("<"))


def from_tensor(tensor, name: str = "tensor") -> np.ndarray:
    """Tensor (protobuf or TensorView) -> read-only array sharing its bytes."""
    dtype = dtype_of(tensor.dtype)
    shape = tuple(tensor.shape)
    if any(d < 0 for d in shape):
        raise TensorError("shape", f"{name}: negative dimension in shape {list(shape)}")
    expected = math.prod(shape) * dtype.itemsize  # exact for any size: no int64 overflow
    data = tensor.data  # a protobuf bytes field builds a new bytes object per access: read it once
    if len(data) != expected:
        raise TensorError(
            "byte_length",
            f"{name}: {len(data)} bytes for shape {list(shape)} {tensor.dtype} (expected {expected})",
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


# -- generated protobuf objects ------------------------------------------------------
def fill(tensor: tensor_pb2.Tensor, array: np.ndarray) -> tensor_pb2.Tensor:
    array = _little_endian(array)
    tensor.dtype = array.dtype.name
    tensor.shape[:] = array.shape
    tensor.data = array.tobytes()
    return tensor


def to_tensor(array: np.ndarray) -> tensor_pb2.Tensor:
    return fill(tensor_pb2.Tensor(), array)


def fill_map(tensors, arrays: Mapping[str, np.ndarray]) -> None:
    """Write arrays into a protobuf map<string, Tensor> field."""
    for name, array in arrays.items():
        fill(tensors[name], array)


def from_map(tensors) -> dict[str, np.ndarray]:
    return {name: from_tensor(t, name) for name, t in tensors.items()}


# -- wire level ----------------------------------------------------------------------
def encode_entry(field: int, name: str, dtype: str, shape: Sequence[int], chunks: Sequence, nbytes: int,
                 offset: int) -> tuple[list, int]:
    """One map<string, Tensor> entry as a list of parts for bytes.join: headers, then the
    data chunks (buffers, joined without an intermediate copy). `offset` is where the entry
    starts in the message; padding puts the data at an aligned offset. Returns (parts,
    offset after the entry)."""
    head = _entry_head(field, name, dtype, tuple(int(d) for d in shape), nbytes, offset % _ALIGN)
    return [head, *chunks], offset + len(head) + nbytes


@functools.lru_cache(maxsize=4096)
def _entry_head(field: int, name: str, dtype: str, shape: tuple[int, ...], nbytes: int, offset: int) -> bytes:
    """Everything of an entry before its data. Streams repeat the same few shapes, so the
    headers are computed once each (offset only matters modulo the alignment)."""
    key = name.encode()
    dt = dtype.encode()
    packed = b"".join(varint(int(d)) for d in shape)
    fixed = b"".join((len_prefix(1, len(key)), key))
    tensor_head = b"".join((len_prefix(1, len(dt)), dt, len_prefix(2, len(packed)) + packed if shape else b""))
    data_head = len_prefix(3, nbytes)

    def build(pad: bytes) -> bytes:
        tensor_len = len(tensor_head) + len(pad) + len(data_head) + nbytes
        value_head = len_prefix(2, tensor_len)
        entry_len = len(fixed) + len(value_head) + tensor_len
        return b"".join((len_prefix(field, entry_len), fixed, value_head, tensor_head, pad, data_head))

    head = build(b"")
    if (offset + len(head)) % _ALIGN == 0:
        return head
    # Each byte of padding moves the data by one, except where the entry's length varints
    # widen (a jump of two, at most twice here), so some size below 2 + 3 * 8 aligns it.
    for size in range(2, 2 + 3 * _ALIGN):  # a padding field: tag, length, size - 2 zero bytes
        head = build(len_prefix(4, size - 2) + bytes(size - 2))
        if (offset + len(head)) % _ALIGN == 0:
            return head
    raise AssertionError(f"no padding aligns field {name!r} at offset {offset}")


def encode_arrays(field: int, arrays: Mapping[str, np.ndarray], offset: int) -> tuple[list, int]:
    """A map<string, Tensor> field holding arrays, as parts for bytes.join."""
    parts = []
    for name, array in arrays.items():
        a = _little_endian(array)
        entry, offset = encode_entry(field, name, a.dtype.name, a.shape, [memoryview(a.reshape(-1).view(np.uint8))],
                                     a.nbytes, offset)
        parts += entry
    return parts, offset


def decode_tensor(buf, start: int, end: int) -> TensorView:
    t = TensorView(data=buf[start:start])
    shape: list[int] = []
    for number, wire_type, a, b in fields(buf, start, end):
        if number == 1:
            expect(number, wire_type, LEN, "Tensor.dtype")
            t.dtype = read_str(buf, a, b, "Tensor.dtype")
        elif number == 2:
            if wire_type == LEN and b - a > MAX_RANK * 10:  # ten bytes per varint at most
                raise WireError(f"Tensor.shape: {b - a} bytes of packed dimensions, the rank limit is {MAX_RANK}")
            shape += read_int64s(buf, wire_type, a, b)
            if len(shape) > MAX_RANK:
                raise WireError(f"Tensor.shape: rank {len(shape)} exceeds the limit {MAX_RANK}")
        elif number == 3:
            expect(number, wire_type, LEN, "Tensor.data")
            t.data = buf[a:b]
        # 4 (padding) and unknown fields are skipped, as protobuf does
    t.shape = tuple(shape)
    return t


def decode_entry(buf, start: int, end: int) -> tuple[str, TensorView]:
    """One map<string, Tensor> entry; absent key/value mean "" / an empty tensor."""
    key, value = "", TensorView(data=buf[start:start])
    for number, wire_type, a, b in fields(buf, start, end):
        if number == 1:
            expect(number, wire_type, LEN, "map key")
            key = read_str(buf, a, b, "map key")
        elif number == 2:
            expect(number, wire_type, LEN, "map value")
            value = decode_tensor(buf, a, b)
    return key, value

