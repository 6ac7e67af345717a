"""Shared pieces of the services tests: configs, a replay server in-process, run helpers."""
from __future__ import annotations

import json
import os
from pathlib import Path
import socket
import subprocess
import sys

from decadqn_core import config as C
from decadqn_core import presets

REPO = Path(__file__).resolve().parents[2]
SMOKE = "configs/smoke/overcooked_v2_cramped_room.yaml"
DECADQN = str(Path(sys.executable).with_name("decadqn"))


def smoke_cfg(*overrides: str) -> C.Config:
    return C.load(presets.resolve(str(REPO / SMOKE)), list(overrides))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def read_rows(run_dir: Path, kind: str) -> list[dict]:
    path = Path(run_dir) / "curves.jsonl"
    if not path.exists():
        return []
    return [r for r in (json.loads(l) for l in path.read_text().splitlines() if l.strip()) if r.get("kind") == kind]


def train_env(tmp_path: Path) -> dict:
    """Environment for `decadqn train` subprocesses: the session's Ray token (conftest.py;
    never the developer's ~/.ray), no inherited service token or Ray address."""
    env = {k: v for k, v in os.environ.items() if k not in ("DECADQN_TOKEN", "RAY_ADDRESS")}
    env.update(PYTHONUNBUFFERED="1")
    return env


def run_dirs(root: Path) -> list[Path]:
    return sorted(p for p in Path(root).iterdir() if (p / "config.yaml").exists())


def decadqn(args: list[str], env: dict, timeout: float, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([DECADQN, *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)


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
    import time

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
