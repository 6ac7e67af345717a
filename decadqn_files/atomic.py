"""Files replaced whole: a reader (Prometheus, a resumed run, `decadqn report`) sees the
old version or the new one, never half of one."""
from __future__ import annotations

from contextlib import contextmanager
import os
from pathlib import Path
import re

_TEMPORARY = re.compile(r"^\.(?P<final>.+)\.tmp-(?P<pid>\d+)(-\d+)?$")


def fsync_dir(directory: str | os.PathLike) -> None:
    """Make a rename in `directory` survive a power cut."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temporary_name(path: Path) -> Path:
    # Hidden, and not matching the final name's glob (e.g. Prometheus' *.json).
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


@contextmanager
def open_exclusive(path: str | os.PathLike, mode: int = 0o600):
    """Open a new file for writing, refusing one that exists or a symlink planted in its
    place (O_EXCL | O_NOFOLLOW): in a directory others can write to, a temporary name
    must not become a way to overwrite someone's file."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    fd = os.open(path, flags, mode)
    with os.fdopen(fd, "wb") as f:
        yield f


def write_atomic(path: str | os.PathLike, data: bytes | str, *, durable: bool = False, mode: int = 0o644) -> Path:
    """Write `data` to a temporary name beside `path`, then rename it over `path`. durable:
    fsync the file and the directory too (checkpoints); a crash then leaves either file."""
    path = Path(path)
    tmp = temporary_name(path)
    tmp.unlink(missing_ok=True)  # our own pid's leftover from a crash: ours to replace
    try:
        with open_exclusive(tmp, mode) as f:
            f.write(data.encode() if isinstance(data, str) else data)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
        if durable:
            fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def remove_stale_temporaries(directory: str | os.PathLike, final: re.Pattern | None = None) -> list[Path]:
    """Delete temporaries a crash left in `directory` (those of processes no longer alive,
    whose final name matches `final` if given); returns what was removed."""
    removed = []
    d = Path(directory)
    if not d.is_dir():
        return removed
    for p in d.iterdir():
        m = _TEMPORARY.match(p.name)
        if not m or (final is not None and not final.match(m["final"])):
            continue
        if int(m["pid"]) != os.getpid() and pid_alive(int(m["pid"])):
            continue
        p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def pid_alive(pid: int) -> bool:
    """Whether a process of this pid exists (one of another user counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
