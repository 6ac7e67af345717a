"""The first call of a jitted program that several processes of one host build alike (the
actors of a run), compiled by one of them at a time.

The actors of a run start together and build the same programs. Each one compiling them
means N compiles of the same program on the same cores at once (SMAX 3m smoke on 2 cores,
cold cache: two actors' `act` compiles took 28 s each, beside the learner's and the
evaluator's; with this, one took 17 s and the other loaded it in 0.7 s), and the persistent
compile cache that should spare the second one is written only when the first finishes.
So the first call takes a file lock named after the program's text, in the cache's
directory: the first process compiles and writes the cache, the next one finds the entry
and loads it. The lock is the cache's, not the run's: any process that shares the cache
and builds the same program waits for the one compiling it, which is what it would load.
Without a persistent local cache (disabled, remote, or a lock that cannot be made) there is
nothing to share, and no lock: the call compiles as before.

A holder that hangs cannot hang the others: a waiter gives up after wait_s, or when it is
asked to stop, and compiles on its own (and says so); the lock is the kernel's, gone with
a holder that dies.
"""
from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import time
from typing import Callable

import jax

log = logging.getLogger(__name__)

LOCK_SUFFIX = ".compiling-lock"  # not the cache's own "-cache"/"-atime" files


def cache_dir(path: str | None = None) -> str | None:
    """This process's persistent compile cache (JAX_COMPILATION_CACHE_DIR, when the cache is
    enabled), or `path`, when it is a local directory (a lock file can be taken there), else None."""
    if path is None:
        path = jax.config.jax_compilation_cache_dir if jax.config.jax_enable_compilation_cache else None
    return path if path and "://" not in path else None


def lock_path(fn, *args) -> str | None:
    """The lock file of fn's program for args, or None without a persistent cache."""
    cache = cache_dir()
    if cache is None:
        return None
    text = fn.lower(*args).as_text()
    return os.path.join(cache, hashlib.sha256(text.encode()).hexdigest()[:32] + LOCK_SUFFIX)


def first_call(fn, *args, what: str = "a program", wait_s: float = 300.0,
               beat: Callable[[str], None] | None = None, stopping: Callable[[], bool] | None = None):
    """fn(*args), its compile (a jitted fn's first call) done by one process sharing the cache
    at a time. beat: called while waiting (a stall watchdog's), with what is waited for, and
    once more when the wait ends; stopping: ends the wait when it returns True."""
    path = lock_path(fn, *args)
    if path is None:
        return fn(*args)
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        # Read-only is enough for flock: a lock file another user of a shared cache made works too.
        fd = os.open(path, os.O_RDONLY | os.O_CREAT, 0o644)
    except OSError as err:  # a cache this process may read but not write: nothing to share through it
        log.info("compile of %s: no lock file (%s); compiling it here", what, err)
        return fn(*args)
    try:
        _acquire(fd, path, what, wait_s, beat, stopping)
        if beat is not None:
            beat(f"compiling {what}")
        return fn(*args)
    finally:
        os.close(fd)  # drops the lock with the file


def _acquire(fd: int, path: str, what: str, wait_s: float, beat, stopping) -> bool:
    start = time.monotonic()
    said = False
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if said:  # the cache has the program now, unless the holder stopped before compiling it
                log.info("compile of %s: lock taken after %.1f s of waiting", what, time.monotonic() - start)
            return True
        except BlockingIOError:
            pass
        except OSError as err:  # e.g. ENOLCK: a file system without locks
            log.info("compile of %s: cannot lock %s (%s); compiling it here", what, path, err)
            return False
        if not said:
            log.info("compile of %s: another process is compiling it (%s); waiting", what, path)
            said = True
        if time.monotonic() - start > wait_s:
            log.warning("compile of %s: waited %.0f s for another process's compile (%s); compiling it here",
                        what, wait_s, path)
            return False
        if stopping is not None and stopping():
            log.info("compile of %s: asked to stop while waiting for another process's compile", what)
            return False
        if beat is not None:
            beat(f"waiting for another process's compile of {what}")
        time.sleep(0.2)
