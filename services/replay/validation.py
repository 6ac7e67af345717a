"""Checks every insert against the table spec before anything is stored.

A request is rejected as a whole, with the gRPC status it deserves and a message naming
the field: INVALID_ARGUMENT for what the client got wrong, RESOURCE_EXHAUSTED for what
exceeds a configured limit. `reason` is a short fixed word used as a metrics label.
"""
from __future__ import annotations

from collections.abc import Mapping

import grpc
import numpy as np

from services.replay.spec import TableSpec
from services.replay.tensors import TensorError, from_tensor


class Rejection(Exception):
    def __init__(self, code: grpc.StatusCode, reason: str, message: str):
        super().__init__(message)
        self.code, self.reason, self.message = code, reason, message


def _invalid(reason: str, message: str) -> Rejection:
    return Rejection(grpc.StatusCode.INVALID_ARGUMENT, reason, message)


def check_names(spec: TableSpec, names) -> None:
    names = set(names)
    unknown = sorted(names - set(spec.names))
    if unknown:
        raise _invalid("unknown_field", f"unknown field(s) {unknown}; the table stores {list(spec.names)}")
    missing = [n for n in spec.names if n not in names]
    if missing:
        raise _invalid("missing_field", f"missing field(s) {missing}")


def validate_insert(spec: TableSpec, tensors: Mapping, max_sequences: int) -> tuple[dict[str, np.ndarray], int]:
    """Decode and check a map<string, Tensor> of K stacked sequences; return (arrays, K)."""
    check_names(spec, tensors.keys())
    count = first = None
    for f in spec.fields:
        t = tensors[f.name]
        if t.dtype != f.dtype:
            raise _invalid("dtype", f"field {f.name}: dtype {t.dtype!r}, expected {f.dtype}")
        shape = tuple(t.shape)
        if len(shape) != len(f.shape) + 1 or shape[1:] != f.shape:
            raise _invalid("shape", f"field {f.name}: shape {list(shape)}, expected {_expected(f)}")
        if count is None:
            count, first = shape[0], f.name
            if count > max_sequences:
                raise Rejection(grpc.StatusCode.RESOURCE_EXHAUSTED, "too_large",
                                f"field {f.name}: {count} sequences in one insert, the limit is {max_sequences}")
            if count <= 0:
                raise _invalid("empty", f"field {f.name}: an insert needs at least one sequence, got {count}")
        elif shape[0] != count:
            raise _invalid("batch_size", f"field {f.name}: {shape[0]} sequences, field {first} has {count}")

    arrays = {}
    for f in spec.fields:
        try:
            a = from_tensor(tensors[f.name], f.name)
        except TensorError as err:
            raise _invalid(err.reason, f"field {f.name}: {err}") from err
        check_values(f, a)
        arrays[f.name] = a
    return arrays, count


def check_arrays(spec: TableSpec, arrays: Mapping[str, np.ndarray]) -> int:
    """The same checks on numpy arrays already in memory (checkpoint restore); returns K."""
    check_names(spec, arrays.keys())
    counts = set()
    for f in spec.fields:
        a = arrays[f.name]
        if a.dtype != f.np_dtype or a.shape[1:] != f.shape:
            raise _invalid("shape", f"field {f.name}: {a.dtype} {list(a.shape)}, expected {f.dtype} {_expected(f)}")
        counts.add(a.shape[0])
        check_values(f, a)
    if len(counts) != 1:
        raise _invalid("batch_size", f"fields disagree on the number of sequences: {sorted(counts)}")
    return counts.pop()


def check_values(f, a: np.ndarray) -> None:
    if a.size == 0:
        return
    kind = a.dtype.kind
    if kind == "f":
        finite = np.isfinite(a)
        if not finite.all():
            where = np.unravel_index(np.argmin(finite), a.shape)
            raise _invalid("non_finite",
                           f"field {f.name}: non-finite value {a[where]} at index {list(map(int, where))}")
    elif kind == "b":
        # Any byte other than 0/1 is a bool numpy would silently treat as True.
        raw = a.view(np.uint8)
        if raw.max() > 1:
            where = np.unravel_index(np.argmax(raw > 1), a.shape)
            raise _invalid("bool", f"field {f.name}: byte {raw[where]} at index {list(map(int, where))} is not 0/1")
        return
    if f.low is not None or f.high is not None:
        lo, hi = a.min(), a.max()
        if (f.low is not None and lo < f.low) or (f.high is not None and hi >= f.high):
            bad = lo if (f.low is not None and lo < f.low) else hi
            raise _invalid("out_of_range",
                           f"field {f.name}: value {bad} outside [{_fmt(f.low, '-inf')}, {_fmt(f.high, 'inf')})")


def _expected(f) -> str:
    return "[" + ", ".join(["K", *map(str, f.shape)]) + "]"


def _fmt(x: float | None, unbounded: str) -> str:
    if x is None:
        return unbounded
    return str(int(x)) if float(x).is_integer() else str(x)
