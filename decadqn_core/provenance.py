"""Where a run's result came from: the code's git commit, versions, host and command line.

Written to `provenance.json` next to the curves so that a number in a table can be traced
to the code that produced it; the W&B and TensorBoard loggers carry the same record.
"""
from __future__ import annotations

from importlib import metadata
import json
import os
from pathlib import Path
import platform
import shlex
import socket
import subprocess
import sys
import time

from decadqn_files.atomic import write_atomic

FILE = "provenance.json"
# The source tree of this package: a checkout's root, or site-packages for an installed wheel.
SOURCE_ROOT = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(SOURCE_ROOT), *args], capture_output=True, text=True,
                          timeout=30, check=True).stdout


def git_state() -> dict:
    """{commit, dirty, changes, root}, or commit None and the reason it is unknown."""
    try:
        top = _git("rev-parse", "--show-toplevel").strip()
    except FileNotFoundError:
        return {"commit": None, "reason": "git is not installed"}
    except subprocess.CalledProcessError as err:
        # e.g. "not a git repository", or git refusing a checkout owned by another user
        why = (err.stderr or "").strip().splitlines()
        return {"commit": None, "reason": f"{SOURCE_ROOT} is not a usable git checkout (an installed "
                                          f"package?): {why[0] if why else err}"}
    except (subprocess.TimeoutExpired, OSError) as err:
        return {"commit": None, "reason": f"git failed in {SOURCE_ROOT}: {err}"}
    # An installed package can sit inside some other repository (a venv in a project): that
    # repository's commit says nothing about this code.
    if Path(top).resolve() != SOURCE_ROOT:
        return {"commit": None, "reason": f"{SOURCE_ROOT} is inside the git repository {top}, not its root "
                                          f"(an installed package?)"}
    try:
        commit = _git("rev-parse", "HEAD").strip()
        # Untracked source files count too: they change what runs as much as an edit does.
        changes = [line for line in _git("status", "--porcelain").splitlines() if line.strip()]
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired, OSError) as err:
        return {"commit": None, "reason": f"git failed in {SOURCE_ROOT}: {err}"}
    return {"commit": commit, "dirty": bool(changes), "changes": changes[:50], "root": str(SOURCE_ROOT)}


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def collect(mode: str) -> dict:
    return {
        "git": git_state(),
        "decadqn_version": _version("decadqn"),
        "python": platform.python_version(),
        "versions": {d: _version(d) for d in ("jax", "jaxlib", "flax", "optax", "jaxmarl", "ray")},
        "host": socket.gethostname(),
        "pid": os.getpid(),  # which process trains it (a sweep's run: a Ray worker)
        "command": shlex.join(sys.argv),
        "cwd": str(Path.cwd()),
        "mode": mode,
        "started_unix": time.time(),
    }


def write(run_path: str | Path, mode: str) -> dict:
    """This session's provenance into run_path/provenance.json. A resumed run may run other
    code than its first session did: earlier sessions' records are kept under `previous`."""
    path = Path(run_path) / FILE
    record = collect(mode)
    previous = []
    if path.exists():
        try:
            old = json.loads(path.read_text())
            previous = old.pop("previous", []) + [old]
        except (OSError, ValueError):
            previous = []
    record["session"] = len(previous) + 1
    if previous:
        record["previous"] = previous
    write_atomic(path, json.dumps(record, indent=2))
    return record


def summary_line(record: dict) -> str:
    """One line for W&B's notes: version, commit, host and command."""
    git = record["git"]
    code = (f"commit {git['commit'][:12]}{' (dirty)' if git.get('dirty') else ''}" if git.get("commit")
            else f"no commit ({git.get('reason')})")
    return (f"decadqn {record.get('decadqn_version')}, {code}, on {record['host']}: {record['command']}")
