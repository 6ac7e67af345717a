"""A run directory: the config it ran with, curves as JSONL, a final summary.

Plots and tables are made from these files, so they need no Prometheus server.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import yaml

from decadqn_core.config import Config, to_dict


def _jsonable(v):
    if hasattr(v, "tolist"):
        v = v.tolist()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    return v


class RunDir:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.curves = self.path / "curves.jsonl"

    @classmethod
    def create(cls, cfg: Config, mode: str) -> "RunDir":
        stamp = time.strftime("%Y%m%d-%H%M%S")
        base = f"{cfg.run.name}-{cfg.algo.name}-{env_label(cfg)}-s{cfg.train.seed}-{mode}-{stamp}"
        path = Path(cfg.run.run_dir) / base
        n = 1
        while path.exists():
            path = Path(cfg.run.run_dir) / f"{base}-{n}"
            n += 1
        run = cls(path)
        run.write_config(cfg)
        return run

    def write_config(self, cfg: Config) -> None:
        self.write_atomic("config.yaml", yaml.safe_dump(to_dict(cfg), sort_keys=False))

    def write_atomic(self, name: str, text: str) -> None:
        tmp = self.path / f".{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, self.path / name)

    def log(self, row: dict) -> None:
        with self.curves.open("a") as f:
            f.write(json.dumps({k: _jsonable(v) for k, v in row.items()}) + "\n")

    def read_curves(self) -> list[dict]:
        if not self.curves.exists():
            return []
        return [json.loads(line) for line in self.curves.read_text().splitlines() if line.strip()]

    def write_summary(self, summary: dict) -> None:
        self.write_atomic("summary.json", json.dumps({k: _jsonable(v) for k, v in summary.items()}, indent=2))


def env_label(cfg: Config) -> str:
    e = cfg.env
    if e.name in ("overcooked_v2", "overcooked"):
        return f"{e.name}-{e.layout}"
    if e.name == "smax":
        suffix = ("-fixtypes" if e.fix_unit_types else "") + ("-fixpos" if e.fix_start_positions else "")
        return f"smax-{e.map}{suffix}"
    return e.name
