"""Atomic table checkpoints.

Format: one npz-compatible zip per checkpoint, `<dir>/<table>/ckpt-<n>.npz` (stored, not
compressed), holding `meta.json` (format, spec, counters, rate limiter, sampler RNG) and one
`<field>.npy` per field of shape [size, *field.shape], oldest sequence first. `np.load`
opens it. It is written to a temporary name, fsynced, renamed over, and the directory
fsynced, so a crash leaves either the previous checkpoint or the new one, never a torn one.

Fencing (decadqn_files/fence.py): a server takes the directory's next epoch before it
restores, and renames each checkpoint into place and prunes older ones only while that
epoch is still the directory's. An older server that outlived a partition beside its
replacement can neither checkpoint nor delete the newer one's files, and its inserts never
become durable (FencedError).
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path
import re
import threading
import time
import zipfile

import numpy as np

from decadqn_files import fence as fencing
from decadqn_files.atomic import fsync_dir, open_exclusive, remove_stale_temporaries, temporary_name
from services.replay.spec import TableSpec
from services.replay.table import SpecMismatch, Table
from services.replay.validation import Rejection, check_arrays, check_values

log = logging.getLogger(__name__)

FORMAT = "decadqn-replay-checkpoint"
VERSION = 2  # v2: per-writer accounts (v1 files, with a last number per writer, still load)
_READABLE = (1, 2)
_NAME = re.compile(r"^ckpt-(\d{10})\.npz$")


class CheckpointError(RuntimeError):
    pass


class FencedError(CheckpointError):
    """A newer server took the checkpoint directory's epoch: this one may not checkpoint."""


EPOCH_FILE, LOCK_FILE = fencing.EPOCH_FILE, fencing.LOCK_FILE


class Checkpointer:
    def __init__(self, directory: str | os.PathLike, keep: int = 2, fence: bool = False):
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        self.directory = Path(directory)
        self.keep = keep
        self._lock = threading.Lock()  # numbering and pruning, across tables and callers
        self._fence = fencing.Fence(self.directory, "replay server", FencedError, CheckpointError)
        if fence:
            self._fence.take()
        # A crash mid-checkpoint leaves a temporary as large as the table; nobody else would remove it.
        if self.directory.is_dir():
            for d in self.directory.iterdir():
                for stale in remove_stale_temporaries(d, _NAME):
                    log.warning("removed %s, left by a checkpoint that did not finish", stale)

    def _table_dir(self, table: str) -> Path:
        return self.directory / table

    @property
    def epoch(self) -> int | None:
        return self._fence.epoch

    _make_dir = staticmethod(fencing.make_dir)

    def _dir_lock(self):
        return self._fence.lock()

    def _read_epoch(self) -> int:
        return self._fence.current()

    def check_fence(self) -> None:
        """Raise FencedError when a newer server took the directory (call under _dir_lock for
        a decision that holds while acting on it)."""
        self._fence.check()

    def list(self, table: str) -> list[Path]:
        d = self._table_dir(table)
        if not d.is_dir():
            return []
        return sorted((p for p in d.iterdir() if _NAME.match(p.name)), key=lambda p: p.name)

    def save(self, table: Table, hold_inserts: bool = False) -> tuple[Path, dict]:
        """Write a checkpoint of table; returns (path, the state it holds). Inserts go on
        while it is written (the table's copy-on-write snapshot); hold_inserts=True makes
        them wait for the whole write instead, as before (kept for benchmarks/checkpoint_stall.py)."""
        with self._lock:
            self.check_fence()  # early: a fenced server writes nothing at all
            d = self._table_dir(table.name)
            self._make_dir(d)
            existing = self.list(table.name)
            number = int(_NAME.match(existing[-1].name)[1]) + 1 if existing else 1
            final = d / f"ckpt-{number:010d}.npz"
            tmp = temporary_name(final)
            started = time.monotonic()
            try:
                with (table.frozen() if hold_inserts else table.snapshot()) as (state, contents):
                    if state["spec"] is None:
                        raise CheckpointError(f"table {table.name} has no spec yet: nothing to checkpoint")
                    meta = _meta(state)
                    tmp.unlink(missing_ok=True)
                    with open_exclusive(tmp) as f:
                        with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
                            zf.writestr("meta.json", json.dumps(meta))
                            for field in state["spec"].fields:
                                chunks = (contents[field.name] if hold_inserts
                                          else _snapshot_chunks(contents, field, state["size"]))
                                _write_npy(zf, field.name, field.np_dtype, (state["size"], *field.shape), chunks)
                        f.flush()
                        os.fsync(f.fileno())
                with self._dir_lock():
                    self.check_fence()
                    if final.exists():  # a newer server numbered one alike meanwhile (unfenced use)
                        raise CheckpointError(f"{final} appeared while it was written; not replacing it")
                    os.replace(tmp, final)
                    fsync_dir(d)
                    for old in self.list(table.name)[:-self.keep]:
                        old.unlink(missing_ok=True)
            finally:
                tmp.unlink(missing_ok=True)
            log.info("table %s: checkpoint %s (%d sequences) in %.2fs", table.name, final,
                     state["size"], time.monotonic() - started)
            return final, meta

    def restore_latest(self, table: Table) -> Path | None:
        """Restore the newest valid checkpoint. One whose bytes fail their checks (format,
        CRC, shapes) is set aside (renamed *.corrupt) and the next older tried. A file that
        cannot be *read* (permission, I/O error) is no evidence against its contents: that
        raises, and the service does not start, rather than start empty and lose the table.
        So does a directory whose every checkpoint is corrupt."""
        candidates = self.list(table.name)
        for path in reversed(candidates):
            try:
                meta = restore_into(path, table)
            except SpecMismatch:  # a valid checkpoint of another table: the configuration is wrong, not the file
                raise
            except OSError as err:
                raise CheckpointError(f"table {table.name}: cannot read checkpoint {path}: {err}; fix the file's "
                                      "access (nothing was set aside or lost)") from err
            except (CheckpointError, ValueError, KeyError, zipfile.BadZipFile) as err:
                log.error("table %s: checkpoint %s is corrupt (%s); setting it aside", table.name, path, err)
                path.rename(path.with_suffix(".npz.corrupt"))
                continue
            table.stats.last_checkpoint_path = str(path)
            log.info("table %s: restored %s: %d sequences, %d inserts, %d samples",
                     table.name, path, table.size, meta["inserts"], meta["samples"])
            return path
        if not candidates and self.epoch is not None and self.epoch > 1:
            # Earlier servers used this directory: if any said inserts were durable, they are
            # gone (each writer that trimmed them says how many when it meets this server).
            log.warning("table %s: no checkpoint in %s though %d earlier server start(s) used this directory: "
                        "starting empty; durable inserts they acknowledged, if any, are lost",
                        table.name, self._table_dir(table.name), self.epoch - 1)
        if candidates:
            raise CheckpointError(
                f"table {table.name}: all {len(candidates)} checkpoints in {self._table_dir(table.name)} are "
                "corrupt (set aside as *.corrupt); refusing to start with an empty table. Move the directory "
                "away to start afresh.")
        return None


_CHUNK_BYTES = 4 << 20  # what a restore holds of a field at a time (twice, while zipfile joins it)


def restore_into(path: str | os.PathLike, table: Table) -> dict:
    """Restore a checkpoint into `table`, streaming each field from the file into the ring
    in chunks (checked as they arrive) rather than reading whole fields first: a table that
    fills half the machine's memory can be restored. Returns the meta. Raises
    CheckpointError (format, shapes, values, CRC), OSError (the file cannot be read)."""
    with zipfile.ZipFile(path) as zf:
        meta = _read_meta(zf, path)
        spec = TableSpec.from_dicts(meta["spec"])
        saved = int(meta["size"])

        def fill(buffers, skip: int, slots) -> None:
            for field in spec.fields:
                with zf.open(f"{field.name}.npy") as f:
                    _stream_field(f, field, saved, skip, buffers[field.name], slots, path)

        try:
            table.restore(meta, spec, fill=fill)
        except Rejection as err:
            raise CheckpointError(f"{path}: {err.message}") from err
    return meta


def _stream_field(f, field, saved: int, skip: int, buf: np.ndarray, slots: np.ndarray, path) -> None:
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    else:
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    if dtype != field.np_dtype or tuple(shape) != (saved, *field.shape) or fortran:
        raise CheckpointError(f"{path}: {field.name}.npy holds {dtype} {list(shape)}, the meta says "
                              f"{field.dtype} {[saved, *field.shape]}")
    row = max(1, field.nbytes)
    per_chunk = max(1, _CHUNK_BYTES // row)
    for start in range(0, saved, per_chunk):
        n = min(per_chunk, saved - start)
        data = f.read(n * field.nbytes)
        if len(data) != n * field.nbytes:
            raise CheckpointError(f"{path}: {field.name}.npy ends after {start} of {saved} sequences")
        chunk = np.frombuffer(data, field.np_dtype).reshape((n, *field.shape))
        check_values(field, chunk)
        lo, hi = max(start, skip), start + n
        if hi > lo:
            buf[slots[lo - skip:hi - skip]] = chunk[lo - start:]
    if f.read(1):  # reading to the end is also what makes zipfile check the member's CRC
        raise CheckpointError(f"{path}: {field.name}.npy is longer than {saved} sequences")


def _read_meta(zf: zipfile.ZipFile, path) -> dict:
    meta = json.loads(zf.read("meta.json"))
    if meta.get("format") != FORMAT or meta.get("version") not in _READABLE:
        raise CheckpointError(f"{path}: not a {FORMAT} v{VERSION} file "
                              f"({meta.get('format')} v{meta.get('version')})")
    return meta


def load(path: str | os.PathLike) -> tuple[dict, TableSpec, dict[str, np.ndarray]]:
    """Read a checkpoint: (meta, spec, arrays oldest-first). Raises CheckpointError."""
    with zipfile.ZipFile(path) as zf:
        meta = _read_meta(zf, path)
        spec = TableSpec.from_dicts(meta["spec"])
        arrays = {}
        for field in spec.fields:
            with zf.open(f"{field.name}.npy") as f:  # zipfile checks the CRC as it reads
                arrays[field.name] = np.lib.format.read_array(f, allow_pickle=False)
    try:
        count = check_arrays(spec, arrays)
    except Rejection as err:
        raise CheckpointError(f"{path}: {err.message}") from err
    if count != meta["size"]:
        raise CheckpointError(f"{path}: holds {count} sequences, meta says {meta['size']}")
    return meta, spec, arrays


def _meta(state: dict) -> dict:
    stats = state["stats"]
    return {
        "format": FORMAT, "version": VERSION, "created_unix": time.time(),
        "table": state["name"], "max_size": state["max_size"], "size": state["size"],
        "inserts": state["inserts"], "samples": state["samples"],
        "spec": state["spec"].to_dicts(),
        "rate_limiter": {k: state["rate_limiter"][k]
                         for k in ("min_size", "samples_per_insert", "error_buffer", "cursor")},
        "stats": {"inserted_bytes": stats.inserted_bytes, "sampled_bytes": stats.sampled_bytes},
        "rng": state["rng"],
        "writers": state["writers"],  # idempotency keys: a resend after a restore is still a duplicate
        "fenced_writers": state.get("fenced_writers", []),  # a restore keeps earlier incarnations out
    }


def _snapshot_chunks(read, field, size: int):
    """A field of a snapshot in chunks of _CHUNK_BYTES, each copied out under the table's lock
    and written outside it."""
    per_chunk = max(1, _CHUNK_BYTES // max(1, field.nbytes))
    for lo in range(0, size, per_chunk):
        yield read(field.name, lo, min(size, lo + per_chunk))


def _write_npy(zf: zipfile.ZipFile, name: str, dtype: np.dtype, shape: tuple, chunks) -> None:
    """One .npy member streamed from several ring slices, without joining them in memory."""
    with zf.open(f"{name}.npy", "w", force_zip64=True) as out:
        header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
        np.lib.format.write_array_header_2_0(out, header)
        for chunk in chunks:
            if chunk.size:
                out.write(np.ascontiguousarray(chunk).reshape(-1).view(np.uint8).data)

