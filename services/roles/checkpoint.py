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
from decadqn_files.fence import Fence

log = logging.getLogger(__name__)

FORMAT = "decadqn-learner-checkpoint"
# v2: the state is a msgpack body stored beside its sha256, so a flipped bit is found at
# load instead of training on from corrupt parameters. v3: the sha256 covers the header
# (format, version) too, so a flipped version byte cannot make the file read as another
# version. v1 (no checksum) and v2 files still load.
VERSION = 3
_READABLE = (1, 2, 3)
_V1_KEYS = {"train", "key", "counters", "config"}


def _checksum(version: int, body: bytes) -> str:
    h = hashlib.sha256()
    if version >= 3:
        h.update(f"{FORMAT}\0{version}\0".encode())
    h.update(body)
    return h.hexdigest()
_NAME = re.compile(r"^ckpt-(\d{10})\.msgpack$")


class CheckpointError(RuntimeError):
    pass


class CheckpointMismatch(CheckpointError):
    """A readable checkpoint of other networks (a different config): never set aside."""


class CheckpointUnreadable(CheckpointError):
    """The file could not be read (permission, I/O error): says nothing against its bytes,
    so it is never set aside; the role fails instead of starting from step 0."""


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
         keep: int = 2, fence: Fence | None = None) -> Path:
    """fence: the epoch this learner took on the directory (LearnerLoop). With one, the file
    is renamed into place and older ones pruned only while that epoch is the directory's: a
    learner that outlived a partition beside its replacement gets FencedError instead of
    deleting the replacement's checkpoints or leaving a newer-numbered one of its own."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    step = int(counters["grad_steps"])
    body = serialization.msgpack_serialize({
        "train": serialization.to_state_dict(_host(train_state)),
        "key": np.asarray(jax.device_get(key)),
        "counters": {k: int(v) for k, v in counters.items()},
        "config": config_yaml,
    })
    payload = {"format": FORMAT, "version": VERSION, "sha256": _checksum(VERSION, body), "body": body}
    data = serialization.msgpack_serialize(payload)
    if fence is None:
        final = write_atomic(d / f"ckpt-{step:010d}.msgpack", data, durable=True)
        _prune(d, keep)
        return final
    fence.check()  # early: a fenced learner serializes nothing to disk
    with fence.lock():
        fence.check()
        final = write_atomic(d / f"ckpt-{step:010d}.msgpack", data, durable=True)
        _prune(d, keep)
    return final


def _prune(d: Path, keep: int) -> None:
    for old in list_checkpoints(d)[:-keep]:
        old.unlink(missing_ok=True)


def load(path: str | os.PathLike, train_template: Any) -> tuple[Any, np.ndarray, dict, str]:
    """(train_state shaped like train_template, key, counters, config yaml). Raises CheckpointError."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise CheckpointUnreadable(f"{path}: cannot be read: {err}") from err
    try:
        payload = serialization.msgpack_restore(data)
    except (ValueError, TypeError, KeyError) as err:  # msgpack raises several kinds on garbage
        raise CheckpointError(f"{path}: not msgpack: {err}") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT or payload.get("version") not in _READABLE:
        raise CheckpointError(f"{path}: not a {FORMAT} v{'/v'.join(map(str, _READABLE))} file")
    if payload["version"] >= 2:
        body = payload.get("body")
        if not isinstance(body, bytes) or _checksum(payload["version"], body) != payload.get("sha256"):
            raise CheckpointError(f"{path}: checksum mismatch (sha256 of the state differs from the stored one)")
        try:
            payload = serialization.msgpack_restore(body)
        except (ValueError, TypeError, KeyError) as err:
            raise CheckpointError(f"{path}: state body is not msgpack: {err}") from err
    elif set(payload) - {"format", "version"} != _V1_KEYS:
        # Not what a v1 writer wrote (a later file whose version was damaged, say): corrupt,
        # to be set aside, not a checkpoint "of other networks" that stops the learner.
        raise CheckpointError(f"{path}: says v1 but holds {sorted(set(payload) - {'format', 'version'})}")
    if not isinstance(payload, dict) or not _V1_KEYS <= set(payload):
        raise CheckpointError(f"{path}: the state lacks {sorted(_V1_KEYS - set(payload or {}))}")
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
    """The newest valid checkpoint as load() returns it plus its path, or None when there
    is none. A file whose bytes fail their checks (format, checksum) is set aside
    (*.corrupt) and the next older one tried; a file that cannot be read, or one of other
    networks, raises. So does a directory whose every checkpoint is corrupt: starting from
    step 0 (and resetting replay's limiter to match) would silently throw the run away."""
    candidates = list_checkpoints(directory)
    for path in reversed(candidates):
        try:
            return (*load(path, train_template), path)
        except (CheckpointMismatch, CheckpointUnreadable):
            raise
        except CheckpointError as err:
            log.error("%s; setting it aside", err)
            path.rename(path.with_name(path.name + ".corrupt"))
    if candidates:
        raise CheckpointError(f"{directory}: all {len(candidates)} learner checkpoints are corrupt (set aside as "
                              "*.corrupt); refusing to start from step 0. Move them away to start afresh.")
    return None
