"""Table specs: the fields of one stored sequence, each with dtype, shape and optional bounds.

Services know sequences only through a spec; `sequence_spec` builds the one from the data
contract in docs/design.md, with the sizes an environment adapter reports.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
import math
import re

import numpy as np

from services.proto_gen.decadqn.v1 import replay_pb2
from services.replay.tensors import DTYPES, TensorError

_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")


@dataclass(frozen=True)
class FieldSpec:
    name: str
    dtype: str
    shape: tuple[int, ...]
    low: float | None = None  # inclusive
    high: float | None = None  # exclusive

    def __post_init__(self):
        if not _NAME.match(self.name):
            raise ValueError(f"field name {self.name!r} must match {_NAME.pattern}")
        if self.dtype not in DTYPES:
            raise ValueError(f"field {self.name}: dtype {self.dtype!r} not one of {sorted(DTYPES)}")
        object.__setattr__(self, "shape", tuple(int(d) for d in self.shape))
        if any(d < 0 for d in self.shape):
            raise ValueError(f"field {self.name}: negative dimension in {list(self.shape)}")
        if self.low is not None and self.high is not None and not self.low < self.high:
            raise ValueError(f"field {self.name}: empty range [{self.low}, {self.high})")

    @property
    def np_dtype(self) -> np.dtype:
        return np.dtype(self.dtype)

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.np_dtype.itemsize

    def to_dict(self) -> dict:
        out = {"name": self.name, "dtype": self.dtype, "shape": list(self.shape)}
        if self.low is not None:
            out["low"] = self.low
        if self.high is not None:
            out["high"] = self.high
        return out


@dataclass(frozen=True)
class TableSpec:
    fields: tuple[FieldSpec, ...]

    def __post_init__(self):
        object.__setattr__(self, "fields", tuple(self.fields))
        if not self.fields:
            raise ValueError("a table spec needs at least one field")
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate field names in spec: {names}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    @property
    def sequence_nbytes(self) -> int:
        return sum(f.nbytes for f in self.fields)

    def __getitem__(self, name: str) -> FieldSpec:
        for f in self.fields:
            if f.name == name:
                return f
        raise KeyError(name)

    # -- conversions ---------------------------------------------------------------
    def to_dicts(self) -> list[dict]:
        return [f.to_dict() for f in self.fields]

    @classmethod
    def from_dicts(cls, items: Iterable[Mapping]) -> "TableSpec":
        fields = []
        for item in items:
            unknown = set(item) - {"name", "dtype", "shape", "low", "high"}
            if unknown:
                raise ValueError(f"spec field {item.get('name')!r}: unknown keys {sorted(unknown)}")
            fields.append(FieldSpec(item["name"], item["dtype"], tuple(item["shape"]),
                                    item.get("low"), item.get("high")))
        return cls(tuple(fields))

    def to_proto(self, out: replay_pb2.TableSpec | None = None) -> replay_pb2.TableSpec:
        out = replay_pb2.TableSpec() if out is None else out
        for f in self.fields:
            fp = out.fields.add(name=f.name, dtype=f.dtype, shape=f.shape)
            if f.low is not None:
                fp.low = f.low
            if f.high is not None:
                fp.high = f.high
        return out

    @classmethod
    def from_proto(cls, proto: replay_pb2.TableSpec) -> "TableSpec":
        return cls(tuple(
            FieldSpec(f.name, f.dtype, tuple(f.shape),
                      f.low if f.HasField("low") else None,
                      f.high if f.HasField("high") else None)
            for f in proto.fields
        ))

    @classmethod
    def infer(cls, batch: Mapping) -> "TableSpec":
        """The spec a first insert implies: per field (name -> array or Tensor of shape
        [K, ...]) its dtype and per-sequence shape, no bounds."""
        try:
            fields = []
            for name, x in sorted(batch.items()):
                shape = tuple(x.shape)
                if not shape:
                    raise ValueError(f"field {name}: no leading sequence dimension")
                dtype = x.dtype if isinstance(x.dtype, str) else x.dtype.name
                fields.append(FieldSpec(name, dtype, shape[1:]))
            return cls(tuple(fields))
        except ValueError as err:
            raise TensorError("spec", f"cannot infer a table spec from the first insert: {err}") from err


def sequence_spec(
    *,
    seq_len: int,
    num_agents: int,
    obs_shape: Sequence[int],
    state_shape: Sequence[int],
    num_actions: int,
    hidden: int,
    critic_hidden: int,
    obs_dtype: str = "float32",
    state_dtype: str = "float32",
) -> TableSpec:
    """The sequence contract of docs/design.md (T = seq_len, N agents, A actions)."""
    T, N, A = seq_len, num_agents, num_actions
    return TableSpec((
        FieldSpec("obs", obs_dtype, (T, N, *obs_shape)),
        FieldSpec("state", state_dtype, (T, *state_shape)),
        FieldSpec("action", "int32", (T, N), low=0, high=A),
        FieldSpec("avail", "bool", (T, N, A)),
        FieldSpec("reward", "float32", (T,)),
        FieldSpec("terminated", "bool", (T,)),
        FieldSpec("truncated", "bool", (T,)),
        FieldSpec("first", "bool", (T,)),
        FieldSpec("valid", "bool", (T,)),
        FieldSpec("h0_agents", "float32", (N, hidden)),
        FieldSpec("h0_critic", "float32", (critic_hidden,)),
        FieldSpec("param_version", "int32", (), low=0),
    ))


def overcooked_paper_spec() -> TableSpec:
    """OvercookedV2 cramped_room with the `paper` preset: 49 steps (32 new, burn-in 16 and the
    step before it), about 112 KB per sequence: the table a run of that preset writes
    (tests/services/test_run_config.py holds them equal)."""
    return sequence_spec(seq_len=49, num_agents=2, obs_shape=(5, 5, 30), state_shape=(4, 5, 30),
                         num_actions=6, hidden=512, critic_hidden=1024,
                         obs_dtype="uint8", state_dtype="uint8")
