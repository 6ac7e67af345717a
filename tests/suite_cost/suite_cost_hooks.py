"""What a test suite costs, counted in every process it starts: processes that import JAX,
Ray heads (clusters) and other Ray nodes started, and XLA compilations (persistent-cache
hits, misses, XLA compile requests and their seconds).

Each process appends one JSON line per event to a file of its own in
$DECADQN_SUITE_COST_DIR, as the event happens, so a process that is SIGKILLed (as the fault
tests do) has still counted what it did. The hooks are installed lazily, by an import hook
that acts when `jax` or `ray._private.node` is first imported, so that a process which never
imports them pays nothing and is not counted."""
from __future__ import annotations

import importlib.abc
import json
import os
from pathlib import Path
import sys
import time

_FILE = None


def _record(kind: str, **fields) -> None:
    global _FILE
    root = os.environ.get("DECADQN_SUITE_COST_DIR")
    if not root:
        return
    try:
        if _FILE is None:
            _FILE = open(Path(root) / f"{os.getpid()}-{time.monotonic_ns()}.jsonl", "a", buffering=1)
        pytest_pids = os.environ.get("DECADQN_SUITE_PYTEST_PIDS", "").split(os.pathsep)
        # The test file this is on behalf of: pytest sets the variable around each test in its
        # own processes, and what the test starts (CLI runs, Ray nodes and their workers)
        # inherits the value of the moment it was started. The workers of a Ray head that
        # outlives a test (the session's shared one) read the current test from the file the
        # head names instead (tests/conftest.py writes it at each test's start).
        current = os.environ.get("DECADQN_SUITE_TEST_FILE")
        test = (Path(current).read_text() if current else os.environ.get("PYTEST_CURRENT_TEST", "")).split("::")[0]
        _FILE.write(json.dumps({"kind": kind, "pytest": str(os.getpid()) in pytest_pids, "test": test,
                                **fields}) + "\n")
    except OSError:
        pass  # the directory went away with the session: nothing left to count for


def _on_jax(module) -> None:
    _record("jax_import", argv=" ".join(sys.argv[:3])[:200])
    mon = module.monitoring

    def event(name, **_):
        if name.endswith("/cache_hits"):
            _record("cache_hit")
        elif name.endswith("/cache_misses"):
            _record("cache_miss")

    def duration(name, secs, fun_name="", **_):
        # Wraps compile_or_get_cached: a persistent-cache hit is counted here too, with the
        # (short) time it took to load.
        if name == "/jax/core/compile/backend_compile_duration":
            _record("backend_compile", secs=round(float(secs), 4), fun=str(fun_name)[:80])

    mon.register_event_listener(event)
    mon.register_event_duration_secs_listener(duration)


def _on_ray_node(module) -> None:
    original = module.Node.__init__

    def counted_init(self, ray_params, head=False, shutdown_at_exit=True, spawn_reaper=True,
                     connect_only=False, *args, **kwargs):
        if not connect_only:
            _record("ray_head" if head else "ray_node")
        return original(self, ray_params, head, shutdown_at_exit, spawn_reaper, connect_only, *args, **kwargs)

    module.Node.__init__ = counted_init


_HOOKS = {"jax": _on_jax, "ray._private.node": _on_ray_node}


class _AfterImport(importlib.abc.MetaPathFinder):
    """Finds nothing itself: for the modules above it lets the other finders find the
    module and wraps its loader so that the hook runs once the module has executed."""

    def find_spec(self, name, path=None, target=None):
        hook = _HOOKS.get(name)
        if hook is None:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                break
        else:
            return None
        loader = spec.loader
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        execute = loader.exec_module

        def exec_module(module):
            execute(module)
            try:
                hook(module)
            except Exception:  # counting must never break the process it counts in
                pass

        loader.exec_module = exec_module
        _HOOKS.pop(name)
        return spec


def install() -> None:
    if not any(isinstance(f, _AfterImport) for f in sys.meta_path):
        for name in [n for n in _HOOKS if n in sys.modules]:
            _HOOKS.pop(name)(sys.modules[name])
        sys.meta_path.insert(0, _AfterImport())


def summarise(root: str | os.PathLike) -> dict:
    """Totals over every process's file; the session's pytest processes (the controller and
    xdist workers) are not counted as subprocesses."""
    totals = {"jax_processes": 0, "jax_subprocesses": 0, "jax_pytest": 0, "ray_heads": 0, "ray_nodes": 0,
              "cache_hits": 0, "cache_misses": 0, "backend_compiles": 0, "backend_compile_s": 0.0}
    by_program: dict[str, list] = {}
    by_file: dict[str, list] = {}  # test file -> [compile seconds, JAX-importing subprocesses]
    for path in Path(root).glob("*-*.jsonl"):
        for line in path.read_text(errors="replace").splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # a line cut short by a SIGKILL
            kind = rec.get("kind")
            per_file = by_file.setdefault(rec.get("test") or "(outside a test)", [0.0, 0])
            if kind == "jax_import":
                totals["jax_processes"] += 1
                totals["jax_pytest" if rec.get("pytest") else "jax_subprocesses"] += 1
                per_file[1] += 0 if rec.get("pytest") else 1
            elif kind == "ray_head":
                totals["ray_heads"] += 1
            elif kind == "ray_node":
                totals["ray_nodes"] += 1
            elif kind == "cache_hit":
                totals["cache_hits"] += 1
            elif kind == "cache_miss":
                totals["cache_misses"] += 1
            elif kind == "backend_compile":
                totals["backend_compiles"] += 1
                totals["backend_compile_s"] += rec.get("secs", 0.0)
                entry = by_program.setdefault(rec.get("fun", "?"), [0, 0.0])
                entry[0] += 1
                entry[1] += rec.get("secs", 0.0)
                per_file[0] += rec.get("secs", 0.0)
    totals["backend_compile_s"] = round(totals["backend_compile_s"], 1)
    top = sorted(by_program.items(), key=lambda kv: -kv[1][1])[:8]
    totals["slowest_programs"] = ", ".join(f"{name} {n}x {secs:.0f} s" for name, (n, secs) in top)
    # The files that compiled longest, and every file that started a JAX-importing subprocess.
    ranked = sorted(by_file.items(), key=lambda kv: -kv[1][0])
    files = ranked[:12] + [kv for kv in ranked[12:] if kv[1][1]]
    totals["by_file"] = ", ".join(f"{name.removeprefix('tests/')} {secs:.0f} s/{n}" for name, (secs, n) in files)
    return totals
