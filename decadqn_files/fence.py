"""One writer per checkpoint directory, even when an old one outlives a partition.

A process that takes over a directory (a replay server, a learner restarted on another
host) takes its next epoch (`<dir>/EPOCH`) before it restores. Every checkpoint it then
renames into place, and every old one it prunes, happens under one file lock
(`<dir>/.lock`, fcntl) and only while its epoch is still the directory's. A predecessor
still running behind a partition beside its replacement can then neither write nor
delete a checkpoint: it gets FencedError and stops.
"""
from __future__ import annotations

import fcntl
import logging
import os
from pathlib import Path
import threading

from decadqn_files.atomic import fsync_dir, write_atomic

log = logging.getLogger(__name__)

EPOCH_FILE = "EPOCH"
LOCK_FILE = ".lock"


class FenceError(RuntimeError):
    """The directory's EPOCH file cannot be read as an epoch."""


class FencedError(RuntimeError):
    """A newer process took the directory's epoch: this one may not checkpoint."""


def make_dir(d: Path) -> None:
    """mkdir whose entry survives a power cut: the parent is synced after it."""
    if d.is_dir():
        return
    d.mkdir(parents=True, exist_ok=True)
    fsync_dir(d.parent)


class Fence:
    """The epoch this process holds on `directory` (None until take())."""

    def __init__(self, directory: str | os.PathLike, who: str = "server", error: type = FencedError,
                 unreadable: type = FenceError):
        self.directory = Path(directory)
        self.who = who
        self.epoch: int | None = None
        self._error, self._unreadable = error, unreadable  # the caller's own exception types

    def take(self) -> int:
        make_dir(self.directory)
        with self.lock():
            self.epoch = self.current() + 1
            write_atomic(self.directory / EPOCH_FILE, f"{self.epoch}\n", durable=True)  # syncs the dir too
        log.info("checkpoint directory %s: epoch %d taken by this %s", self.directory, self.epoch, self.who)
        return self.epoch

    def current(self) -> int:
        try:
            return int((self.directory / EPOCH_FILE).read_text().strip() or 0)
        except FileNotFoundError:
            return 0
        except ValueError as err:
            raise self._unreadable(f"{self.directory / EPOCH_FILE}: not an epoch number ({err})") from err

    def check(self) -> None:
        """Raise FencedError when a newer process took the directory (call under lock() for
        a decision that holds while acting on it)."""
        if self.epoch is None:
            return
        current = self.current()
        if current != self.epoch:
            raise self._error(f"checkpoint directory {self.directory}: a newer {self.who} took epoch {current} "
                              f"(this one holds {self.epoch}); this {self.who} may no longer checkpoint"
                              + (" or acknowledge durability" if self.who == "replay server" else ""))

    def lock(self) -> "_FileLock":
        return _FileLock(self.directory / LOCK_FILE)


class _FileLock:
    """An exclusive fcntl lock on a file beside the checkpoints (POSIX record locks also hold
    across hosts on NFS), for the fence's check-and-rename."""

    def __init__(self, path: Path):
        self.path = path

    _in_process: dict[str, threading.Lock] = {}  # record locks do not exclude within one process
    _guard = threading.Lock()

    def __enter__(self):
        with _FileLock._guard:
            self._local = _FileLock._in_process.setdefault(str(self.path.resolve()), threading.Lock())
        self._local.acquire()
        try:
            self._f = open(self.path, "a+")
            fcntl.lockf(self._f, fcntl.LOCK_EX)
        except BaseException:
            self._local.release()
            raise
        return self

    def __exit__(self, *exc) -> None:
        try:
            fcntl.lockf(self._f, fcntl.LOCK_UN)
        finally:
            self._f.close()
            self._local.release()
