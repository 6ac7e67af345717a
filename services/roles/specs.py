"""The replay table spec of a run, built from the core's sequence contract."""
from __future__ import annotations

import numpy as np

from decadqn_core import sequences as S
from decadqn_core.config import Config
from decadqn_core.envs.base import EnvSpec
from services.replay.spec import FieldSpec, TableSpec


# Bounds the replay checks on every insert, beyond dtype and shape.
def _bounds(name: str, spec: EnvSpec) -> tuple[float | None, float | None]:
    if name == "action":
        return 0, spec.num_actions
    if name == "param_version":
        return 0, None
    return None, None


def table_spec(cfg: Config, env_spec: EnvSpec, critic_hidden: int) -> TableSpec:
    t = cfg.train
    fields = []
    for name, (shape, dtype) in S.sequence_spec(env_spec, cfg.network.hidden, critic_hidden, t.num_steps,
                                                t.burn_in, t.reset_every_rollout).items():
        low, high = _bounds(name, env_spec)
        fields.append(FieldSpec(name, np.dtype(dtype).name, tuple(shape), low, high))
    return TableSpec(tuple(fields))
