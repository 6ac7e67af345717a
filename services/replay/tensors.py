"""numpy <-> decadqn.v1.Tensor, the one conversion used by servers and clients alike.

Decoding is zero-copy (np.frombuffer over the message's bytes), so the resulting arrays
are read-only views; copy them if you must write.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from services.proto_gen.decadqn.v1 import tensor_pb2

# Fixed-size little-endian numeric types: anything else (object, strings, datetimes,
# complex) has no place in a sequence and no unambiguous byte layout.
DTYPES = frozenset({
    "bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
    "float16", "float32", "float64",
})


class TensorError(ValueError):
    """A tensor whose bytes cannot be read as the array it claims to be."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def dtype_of(name: str) -> np.dtype:
    if name not in DTYPES:
        raise TensorError("dtype", f"unsupported dtype {name!r}; expected one of {sorted(DTYPES)}")
    return np.dtype(name).newbyteorder("<")


def fill(tensor: tensor_pb2.Tensor, array: np.ndarray) -> tensor_pb2.Tensor:
    array = np.asarray(array)
    if array.dtype.name not in DTYPES:
        raise TensorError("dtype", f"cannot send dtype {array.dtype}; expected one of {sorted(DTYPES)}")
    tensor.dtype = array.dtype.name
    tensor.shape[:] = array.shape
    tensor.data = array.astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
    return tensor


def to_tensor(array: np.ndarray) -> tensor_pb2.Tensor:
    return fill(tensor_pb2.Tensor(), array)


def from_tensor(tensor: tensor_pb2.Tensor, name: str = "tensor") -> np.ndarray:
    dtype = dtype_of(tensor.dtype)
    shape = tuple(tensor.shape)
    if any(d < 0 for d in shape):
        raise TensorError("shape", f"{name}: negative dimension in shape {list(shape)}")
    expected = int(np.prod(shape, dtype=object)) * dtype.itemsize
    data = tensor.data  # each access of a bytes field builds a new bytes object: read it once
    if len(data) != expected:
        raise TensorError(
            "byte_length",
            f"{name}: {len(data)} bytes for shape {list(shape)} {tensor.dtype} (expected {expected})",
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def fill_map(tensors, arrays: Mapping[str, np.ndarray]) -> None:
    """Write arrays into a proto map<string, Tensor> field."""
    for name, array in arrays.items():
        fill(tensors[name], array)


def from_map(tensors) -> dict[str, np.ndarray]:
    return {name: from_tensor(t, name) for name, t in tensors.items()}
