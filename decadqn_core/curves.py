"""A run directory: the config it ran with, where its code came from, curves as JSONL, a
final summary.

Plots and tables are made from these files, so they need no Prometheus server. The
optional W&B and TensorBoard loggers (decadqn_core.loggers) get each row as it is written.
"""
from __future__ import annotations

import json
import logging
import math
from pathlib import Path
import time

import numpy as np
import yaml

from decadqn_core.config import Config, to_dict
from decadqn_files.atomic import write_atomic

log = logging.getLogger("decadqn.curves")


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
        self.sinks: list = []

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
        write_atomic(self.path / name, text)

    def begin(self, cfg: Config, mode: str) -> dict:
        """At the start of a training session (fused, or the distributed driver): record
        provenance.json and open the loggers cfg.logging enables. Returns the provenance."""
        from decadqn_core import loggers, provenance

        record = provenance.write(self.path, mode)
        self.sinks = loggers.open_sinks(cfg.logging, self.path, name=self.path.name, config=to_dict(cfg),
                                        provenance=record)
        return record

    def end(self) -> None:
        """Close the loggers (W&B finishes its run); safe to call more than once."""
        sinks, self.sinks = self.sinks, []
        for sink in sinks:
            try:
                sink.close()
            except Exception as err:  # noqa: BLE001 - the other sinks must still close
                log.warning("closing %s: %s", type(sink).__name__, err)

    def log(self, row: dict) -> None:
        row = {k: _jsonable(v) for k, v in row.items()}
        with self.curves.open("a") as f:
            f.write(json.dumps(row) + "\n")
        for sink in list(self.sinks):
            try:
                sink.log(row)
            except Exception as err:  # noqa: BLE001 - curves.jsonl has the row: a logger must not end a long run
                log.warning("%s failed, no more rows go to it: %s", type(sink).__name__, err)
                self.sinks.remove(sink)
                try:
                    sink.close()
                except Exception:  # noqa: BLE001 - already reported as failed
                    pass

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
    if e.name == "dpomdp":
        return f"dpomdp-{Path(e.problem).stem}-h{e.horizon}"
    return e.name


def train_row(m: dict, env_steps: int, grad_steps: int, sps: float) -> dict:
    """One `kind: train` curve row from the metrics of a stretch of training.

    m holds arrays: per rollout `episodes`, `return_sum`, `shaped_return_sum`, `won_sum` and
    `eps`; per update (aligned with `learned`, 1 where the update ran) the loss metrics. The
    fused trainer passes one entry per iteration for both; the distributed run passes the
    actors' rollouts and the learner's updates, which need not be the same number.
    """
    episodes = float(np.sum(m["episodes"]))
    learned = np.asarray(m.get("learned", []), dtype=float) > 0
    row: dict = {
        "kind": "train", "env_steps": env_steps, "grad_steps": grad_steps,
        "episodes": episodes, "eps": float(np.asarray(m["eps"])[-1]), "env_steps_per_s": sps,
    }
    if episodes > 0:
        row["train_return"] = float(np.sum(m["return_sum"]) / episodes)
        row["train_shaped_return"] = float(np.sum(m["shaped_return_sum"]) / episodes)
        row["train_win_rate"] = float(np.sum(m["won_sum"]) / episodes)
    if learned.any():
        for key in ("loss", "loss_u", "q_mean", "target_mean", "grad_norm"):
            row[key] = float(np.mean(np.asarray(m[key])[learned]))
        row["loss_q"] = np.mean(np.asarray(m["loss_q"])[learned], 0).tolist()
        row["residual"] = np.mean(np.asarray(m["residual"])[learned], 0).tolist()
    return row


def learning_summary(rows: list[dict], total_timesteps: int) -> dict:
    """What benchmarks/smoke_learning.py judges a cramped_room run by:
    the best mean shaped training return over 3 consecutive train rows, and the sparse return
    per finished episode over the second half of the run."""
    rows = [r for r in rows if "train_shaped_return" in r]
    shaped = np.array([r["train_shaped_return"] for r in rows])
    best = max(np.mean(shaped[i:i + 3]) for i in range(len(shaped) - 2))
    half = [r for r in rows if r["env_steps"] > total_timesteps / 2]
    episodes = sum(r["episodes"] for r in half)
    sparse = sum(r["train_return"] * r["episodes"] for r in half) / max(episodes, 1.0)
    return {"best_shaped_3": float(best), "sparse_second_half": float(sparse), "episodes_second_half": episodes}
