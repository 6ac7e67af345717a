"""The first call of a jitted program that several processes of one host build alike (the
actors of a run), compiled by one of them at a time.

The actors of a run start together and build the same programs. Each one compiling them
means N compiles of the same program on the same cores at once (SMAX 3m smoke on 2 cores,
cold cache: two actors' `act` compiles took 28 s each, beside the learner's and the
evaluator's; with this, one took 17 s and the other loaded it in 0.7 s), and the persistent
compile cache that should spare the second one is written only when the first finishes.
So the first call takes a file lock named after the program's text, in the cache's
directory: the first process compiles and writes the cache, the next one finds the entry
and loads it. Without a persistent cache there is nothing to share, and no lock.

A holder that hangs cannot hang the others: a waiter gives up after wait_s and compiles on
its own (and says so), and the lock is the kernel's, gone with a holder that dies.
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
    """This process's persistent compile cache (JAX_COMPILATION_CACHE_DIR), or `path`, when it
    is a local directory (a lock file can be taken there), else None."""
    path = jax.config.jax_compilation_cache_dir if path is None else path
    return path if path and "://" not in path else None


def lock_path(fn, *args) -> str | None:
    """The lock file of fn's program for args, or None without a persistent cache."""
    cache = cache_dir()
    if cache is None:
        return None
    text = fn.lower(*args).as_text()
    return os.path.join(cache, hashlib.sha256(text.encode()).hexdigest()[:32] + LOCK_SUFFIX)


def first_call(fn, *args, what: str = "a program", wait_s: float = 600.0,
               beat: Callable[[str], None] | None = None):
    """fn(*args), its compile (a jitted fn's first call) done by one process of this host at a
    time. beat: called while waiting (a stall watchdog's), with what is waited for."""
    path = lock_path(fn, *args)
    if path is None:
        return fn(*args)
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        lock = open(path, "a")
    except OSError as err:  # a cache this process may read but not write: nothing to share through it
        log.info("compile of %s: no lock file (%s); compiling it here", what, err)
        return fn(*args)
    with lock:
        held = _acquire(lock, path, what, wait_s, beat)
        try:
            return fn(*args)
        finally:
            if held:
                fcntl.flock(lock, fcntl.LOCK_UN)


def _acquire(lock, path: str, what: str, wait_s: float, beat) -> bool:
    start = time.monotonic()
    deadline = start + wait_s
    said = False
    while True:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            if said:  # the cache has the program now, unless the holder stopped before compiling it
                log.info("compile of %s: lock taken after %.1f s of waiting", what, time.monotonic() - start)
            return True
        except BlockingIOError:
            pass
        if not said:
            log.info("compile of %s: another process of this host is compiling it (%s); waiting", what, path)
            said = True
        if time.monotonic() > deadline:
            log.warning("compile of %s: waited %.0f s for another process's compile (%s); compiling it here",
                        what, wait_s, path)
            return False
        if beat is not None:
            beat(f"waiting for another process's compile of {what}")
        time.sleep(0.2)
