"""Atomic learner checkpoints: the whole learner state in one file.

`<dir>/ckpt-<grad_steps>.msgpack` holds the TrainState (online and target parameters,
optimizer state, gradient-step counter), the learner's RNG key, its counters and the
config it ran with. Written to a temporary name, fsynced, renamed over and the directory
fsynced: a crash leaves the previous checkpoint or the new one, never a torn file.
"""
from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path
import re
from typing import Any

from flax import serialization
import jax
import numpy as np

from decadqn_files.atomic import write_atomic

log = logging.getLogger(__name__)

FORMAT = "decadqn-learner-checkpoint"
VERSION = 1
_NAME = re.compile(r"^ckpt-(\d{10})\.msgpack$")


class CheckpointError(RuntimeError):
    pass


class CheckpointMismatch(CheckpointError):
    """A readable checkpoint of other networks (a different config): never set aside."""


def _host(tree: Any) -> Any:
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def digest(tree: Any) -> str:
    """sha256 over every leaf (dtype, shape, bytes) in tree order: equal states, equal digests."""
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(_host(tree)):
        a = np.ascontiguousarray(leaf)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def list_checkpoints(directory: str | os.PathLike) -> list[Path]:
    d = Path(directory)
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if _NAME.match(p.name))


def save(directory: str | os.PathLike, train_state: Any, key: Any, counters: dict, config_yaml: str,
         keep: int = 2) -> Path:
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    step = int(counters["grad_steps"])
    payload = {
        "format": FORMAT, "version": VERSION,
        "train": serialization.to_state_dict(_host(train_state)),
        "key": np.asarray(jax.device_get(key)),
        "counters": {k: int(v) for k, v in counters.items()},
        "config": config_yaml,
    }
    final = write_atomic(d / f"ckpt-{step:010d}.msgpack", serialization.msgpack_serialize(payload), durable=True)
    for old in list_checkpoints(d)[:-keep]:
        old.unlink(missing_ok=True)
    return final


def load(path: str | os.PathLike, train_template: Any) -> tuple[Any, np.ndarray, dict, str]:
    """(train_state shaped like train_template, key, counters, config yaml). Raises CheckpointError."""
    try:
        payload = serialization.msgpack_restore(Path(path).read_bytes())
    except (OSError, ValueError, TypeError) as err:
        raise CheckpointError(f"{path}: unreadable: {err}") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT or payload.get("version") != VERSION:
        raise CheckpointError(f"{path}: not a {FORMAT} v{VERSION} file")
    try:
        train = serialization.from_state_dict(train_template, payload["train"])
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointMismatch(f"{path}: does not fit this config's networks: {err}") from err
    _check_shapes(train_template, train, path)
    return train, np.asarray(payload["key"]), dict(payload["counters"]), payload["config"]


def _check_shapes(template: Any, restored: Any, path) -> None:
    for (p, a), b in zip(jax.tree_util.tree_leaves_with_path(template), jax.tree_util.tree_leaves(restored)):
        if np.shape(a) != np.shape(b):
            raise CheckpointMismatch(f"{path}: {jax.tree_util.keystr(p)} has shape {np.shape(b)}, "
                                  f"this config's networks need {np.shape(a)}")


def load_latest(directory: str | os.PathLike, train_template: Any):
    """The newest readable checkpoint as load() returns it plus its path, or None. An
    unreadable file is set aside (*.corrupt) and the next older one tried."""
    for path in reversed(list_checkpoints(directory)):
        try:
            return (*load(path, train_template), path)
        except CheckpointMismatch:
            raise
        except CheckpointError as err:
            log.error("%s; setting it aside", err)
            path.rename(path.with_name(path.name + ".corrupt"))
    return None
