"""Shared pieces of the services tests: configs, a replay server in-process, run helpers."""
from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys

from ray_head import free_port  # noqa: F401 -- one free_port for the suite's helpers

from decadqn_core import config as C
from decadqn_core import presets

REPO = Path(__file__).resolve().parents[2]
SMOKE = "configs/smoke/overcooked_v2_cramped_room.yaml"
# For tests of the distributed system rather than of an environment: Dec-Tiger's tiny networks
# compile in seconds, so each role a test kills is back in seconds (on cramped_room's CNNs a
# restart compiled for a minute on 2 cores).
SMALL = "configs/smoke/dpomdp_dectiger.yaml"
DECADQN = str(Path(sys.executable).with_name("decadqn"))


def smoke_cfg(*overrides: str) -> C.Config:
    return C.load(presets.resolve(str(REPO / SMOKE)), list(overrides))


def small_cfg(*overrides: str) -> C.Config:
    return C.load(presets.resolve(str(REPO / SMALL)), list(overrides))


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

