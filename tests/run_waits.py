"""Waiting on a run the tests watch, and what to show when the wait gives up: shared by
the services and observability tests (tests/ is on sys.path through its conftest.py)."""
from __future__ import annotations

from pathlib import Path
import time


def log_tail(run_dir: Path | None, output: list[str] | None = None, lines: int = 40) -> str:
    """What a run said last: its captured output and the tail of each role's log."""
    parts = []
    if output:
        parts.append("--- output ---\n" + "".join(output[-lines:]))
    logs = Path(run_dir) / "logs" if run_dir else None
    if logs is not None and logs.is_dir():
        for log in sorted(logs.glob("*.log")):
            tail = log.read_text(errors="replace").splitlines()[-lines // 4:]
            parts.append(f"--- {log.name} ---\n" + "\n".join(tail))
    return "\n".join(parts) or "(no output or logs yet)"


def wait_for(predicate, timeout: float, what: str, *, alive=None, tail=lambda: ""):
    """predicate()'s first truthy value. Gives up when `alive()` turns false (the run ended)
    or after `timeout` s, naming what it waited for and showing `tail()` (the run's log)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if alive is not None and not alive():
            raise AssertionError(f"the run ended while waiting for {what}\n{tail()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{tail()}")
        time.sleep(0.5)
