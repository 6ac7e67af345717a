"""Per-user private directories (0700) for run secrets and caches.

The system temp directory is shared by every user of a machine: a cache or token there can
be read, replaced or pre-created (as a symlink) by anyone. These live under the user's own
cache directory instead, and are refused when they exist with another owner or wider
permissions than asked."""
from __future__ import annotations

import os
from pathlib import Path
import stat


def cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "decadqn"


def _directory_itself(path: Path) -> os.stat_result:
    """lstat of path, which must be a directory itself: never a symlink planted in its place."""
    info = os.lstat(path)
    if stat.S_ISLNK(info.st_mode) or not stat.S_ISDIR(info.st_mode):
        raise PermissionError(f"{path} is a symlink or not a directory: refusing to use it")
    return info


def private_dir(path: str | os.PathLike) -> Path:
    """Create `path` (and missing parents) mode 0700, or check an existing one: owned by
    this user, not a symlink, no access for group or others."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    info = _directory_itself(path)
    if hasattr(os, "getuid") and info.st_uid != os.getuid():
        raise PermissionError(f"{path} belongs to uid {info.st_uid}, not to this user: refusing to use it")
    if info.st_mode & 0o077:
        os.chmod(path, 0o700)  # ours, but too open (e.g. made by an older version): close it
    return path


def default_compile_cache() -> str:
    """Where compile_cache "user" points: $DECADQN_COMPILE_CACHE when set (e.g. one cache a
    test session or a node's image shares between every process it starts), else this
    user's cache directory."""
    return os.environ.get("DECADQN_COMPILE_CACHE") or str(cache_root() / "jax")


def compile_cache_min_secs() -> float:
    """Programs that compile faster than this are not written to the persistent cache:
    $DECADQN_COMPILE_CACHE_MIN_SECS, default 1 s. 0 caches every program, which pays where
    the same small programs are compiled by many short-lived processes (a test suite)."""
    value = os.environ.get("DECADQN_COMPILE_CACHE_MIN_SECS", "1")
    try:
        secs = float(value)
    except ValueError:
        raise ValueError(f"DECADQN_COMPILE_CACHE_MIN_SECS must be a number of seconds, not {value!r}") from None
    if secs < 0:
        raise ValueError(f"DECADQN_COMPILE_CACHE_MIN_SECS must be >= 0, not {value!r}")
    return secs


def secrets_dir() -> Path:
    """Where generated tokens are written (0700; files 0600)."""
    return private_dir(cache_root() / "secrets")


USER_CACHE = "user"  # the value of services.compile_cache meaning default_compile_cache()


def resolve_compile_cache(value: str) -> str:
    """A compile_cache setting as a directory: "" (off) stays "", "user" is this user's
    private cache (0700); any other path is taken as given (e.g. a cache a team shares on
    purpose), created 0700 if missing."""
    if not value:
        return ""
    if value == USER_CACHE:
        return str(private_dir(default_compile_cache()))
    path = Path(value).expanduser()
    if not path.exists():
        private_dir(path)
    return str(path)


def shared_dir(path: str | os.PathLike) -> Path:
    """A directory several users write into (a machine's Prometheus discovery directory):
    created sticky and world-writable like /tmp (1777), so each user can add files but
    none can remove or replace another's; an existing one must not be a symlink, and, if
    another user owns it, must be sticky. Files go in through write_atomic (exclusive,
    no-follow temporaries, then a rename that a sticky directory refuses over another
    user's file)."""
    path = Path(path)
    missing = []
    p = path
    while not p.exists() and not p.is_symlink():
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        try:
            os.mkdir(d)
            os.chmod(d, 0o1777)
        except FileExistsError:
            pass
    info = _directory_itself(path)
    if hasattr(os, "getuid") and info.st_uid != os.getuid() and not info.st_mode & stat.S_ISVTX \
            and info.st_mode & 0o022:
        raise PermissionError(f"{path} belongs to uid {info.st_uid} and others may replace files in it "
                              "(not sticky): refusing to write into it")
    return path
