"""services/roles/compile_once.py: processes of one host that build the same program (a
run's actors) compile it once; the others load it from the persistent cache. Two real
processes, held at the lock by the test until both wait there, so which one compiles is the
only thing left to chance; and a holder that never lets go does not hang a waiter."""
from __future__ import annotations

import fcntl
import json
import logging
import os
from pathlib import Path
import subprocess
import sys
import threading
import time

import jax
import jax.numpy as jnp
import pytest

from services.roles import compile_once

REPO = Path(__file__).resolve().parents[2]

# Prints its program's lock path, waits for "go" on stdin, then makes the first call and
# prints what the persistent cache said during it.
CHILD = r"""
import json, logging, sys
import jax, jax.numpy as jnp
from services.roles.compile_once import first_call, lock_path
logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(message)s")
said = {"hits": 0, "misses": 0}
def event(name, **_):
    if name.endswith("/cache_hits"): said["hits"] += 1
    if name.endswith("/cache_misses"): said["misses"] += 1
jax.monitoring.register_event_listener(event)
def body(i, x):
    return jnp.tanh(x @ x.T + i) @ x
fn = jax.jit(lambda x: jax.lax.fori_loop(0, 3, body, x).sum())
x = jnp.linspace(0.0, 1.0, 64 * 64).reshape(64, 64)
print("lock", lock_path(fn, x), flush=True)
sys.stdin.readline()
before = dict(said)
value = float(first_call(fn, x, what="the test program"))
print("done", json.dumps({"value": value, "hits": said["hits"] - before["hits"],
                          "misses": said["misses"] - before["misses"]}), flush=True)
"""


def _line(proc, prefix: str, timeout: float, stderr_log: list[str]) -> str:
    got: list[str] = []
    reader = threading.Thread(target=lambda: got.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout)
    if not got or not got[0].startswith(prefix):
        proc.kill()
        raise AssertionError(f"waited {timeout:.0f}s for a {prefix!r} line, got {got!r}; stderr: "
                             + "".join(stderr_log)[-3000:])
    return got[0].split(" ", 1)[1].strip()


def _drain(stream, into: list[str]) -> threading.Thread:
    t = threading.Thread(target=lambda: into.extend(iter(stream.readline, "")), daemon=True)
    t.start()
    return t


@pytest.mark.subprocess
def test_two_processes_building_one_program_compile_it_once(tmp_path):
    cache = tmp_path / "cache"
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
           "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0", "PYTHONPATH": os.pathsep.join(
               p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)}
    procs, logs = [], []
    for _ in range(2):
        procs.append(subprocess.Popen([sys.executable, "-c", CHILD], cwd=REPO, env=env, text=True,
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE))
        logs.append([])
        _drain(procs[-1].stderr, logs[-1])
    try:
        paths = {_line(p, "lock", 180, log) for p, log in zip(procs, logs)}
        assert len(paths) == 1, paths
        with open(paths.pop(), "a") as held:
            fcntl.flock(held, fcntl.LOCK_EX)  # both will find it taken
            for p in procs:
                p.stdin.write("go\n")
                p.stdin.flush()
            deadline = time.monotonic() + 120
            waiting = lambda: all(any("another process is compiling it" in l for l in log) for log in logs)
            while not waiting():
                assert time.monotonic() < deadline, "both children never said they wait: " + repr(logs)
                time.sleep(0.05)
            fcntl.flock(held, fcntl.LOCK_UN)
        done = [json.loads(_line(p, "done", 180, log)) for p, log in zip(procs, logs)]
    finally:
        for p in procs:
            p.kill()
            p.wait()
    assert done[0]["value"] == done[1]["value"]
    # One compiled (a miss, written to the cache), the other found it there (a hit).
    assert sorted((d["misses"], d["hits"]) for d in done) == [(0, 1), (1, 0)], (done, logs)
    assert all(any(" s of waiting" in l for l in log) for log in logs), logs


def _first_call_while_held(caplog, fn, x, **kw):
    """first_call(fn, x, **kw) while this test holds the program's lock: (value, seconds it took)."""
    path = compile_once.lock_path(fn, x)
    if path is None:
        pytest.skip("no persistent compile cache in this session")
    with open(path, "a") as held, caplog.at_level(logging.INFO, logger=compile_once.__name__):
        fcntl.flock(held, fcntl.LOCK_EX)
        t0 = time.monotonic()
        got = compile_once.first_call(fn, x, **kw)
        return got, time.monotonic() - t0


def test_a_holder_that_never_lets_go_does_not_hang_the_waiter(caplog):
    fn = jax.jit(lambda x: (x * 3.0).sum())
    x = jnp.arange(7.0)
    beats: list[str] = []
    got, waited = _first_call_while_held(caplog, fn, x, what="the stuck program", wait_s=1.0, beat=beats.append)
    assert float(got) == 63.0 and 1.0 <= waited < 30, waited
    assert "waited 1 s for another process's compile" in caplog.text, caplog.text
    assert beats[-1] == "compiling the stuck program"  # the watchdog's word once the wait is over
    assert beats[:-1] and set(beats[:-1]) == {"waiting for another process's compile of the stuck program"}


def test_a_stop_asked_while_waiting_ends_the_wait(caplog):
    fn = jax.jit(lambda x: (x - 1.0).sum())
    x = jnp.arange(4.0)
    asked = threading.Event()
    threading.Timer(0.5, asked.set).start()
    got, waited = _first_call_while_held(caplog, fn, x, what="p", wait_s=600.0, stopping=asked.is_set)
    assert float(got) == 2.0 and 0.5 <= waited < 30, waited
    assert "asked to stop while waiting" in caplog.text, caplog.text


def test_without_a_persistent_cache_there_is_no_lock(monkeypatch):
    monkeypatch.setattr(compile_once, "cache_dir", lambda: None)
    fn = jax.jit(lambda x: x + 1)
    assert compile_once.lock_path(fn, 1.0) is None
    assert float(compile_once.first_call(fn, 1.0)) == 2.0


def test_a_cache_it_cannot_write_or_a_remote_one_takes_no_lock(monkeypatch, tmp_path):
    fn = jax.jit(lambda x: x * 2)
    monkeypatch.setattr(compile_once, "cache_dir", lambda: str(tmp_path / "file" / "below"))
    (tmp_path / "file").write_text("")  # a file where the directory would be: no lock can be made
    assert float(compile_once.first_call(fn, 2.0)) == 4.0
    monkeypatch.undo()
    assert compile_once.cache_dir("gs://bucket/cache") is None and compile_once.cache_dir("") is None
    assert compile_once.cache_dir("/var/cache/jax") == "/var/cache/jax"


def test_a_disabled_cache_takes_no_lock():
    was = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        assert compile_once.cache_dir() is None
    finally:
        jax.config.update("jax_enable_compilation_cache", was)
