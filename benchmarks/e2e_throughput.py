"""End-to-end throughput: fused vs local mode (1 and 2 actors) on the same preset, one run.

    .venv/bin/python benchmarks/e2e_throughput.py [--config PRESET] [--steps N] [--actors 1 2] [--repeat R]

Each mode trains the same config for N env steps; rates are measured once learning runs
(from the second curve row after the first update on, so compiles and the learning_starts
phase are left out). With --repeat R the modes take turns R times (machine load drifts)
and the table shows medians, with the range of the ratio to fused over the rounds: env
steps/s and updates/s, and for the distributed runs the learner's
fraction of time waiting for data, the policy lag (updates the learner had made beyond the
parameters a rollout acted with) and the sample age (updates between acting and learning
from a sequence: policy lag plus time in replay). The local runs are real `decadqn train
--mode local` subprocesses: Ray, gRPC on 127.0.0.1, jaxmarl.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

DEFAULT_CONFIG = "configs/smoke/overcooked_v2_cramped_room.yaml"


def steady(rows: list[dict]) -> list[dict]:
    """Train rows from the second one that has updates on."""
    learning = [r for r in rows if r.get("kind") == "train" and r.get("grad_steps", 0) > 0 and "loss" in r]
    return learning[1:] if len(learning) > 2 else learning


def rates(rows: list[dict]) -> dict:
    """env steps/s and updates/s over the steady rows, weighted by the span each covers."""
    rows = [r for r in rows if r.get("env_steps_per_s")]
    if len(rows) < 2:
        return {}
    spans = []
    for prev, cur in zip(rows, rows[1:]):
        steps = cur["env_steps"] - prev["env_steps"]
        seconds = steps / cur["env_steps_per_s"]
        spans.append((steps, cur["grad_steps"] - prev["grad_steps"], seconds))
    steps, updates, seconds = (sum(x) for x in zip(*spans))
    return {"env_steps_per_s": steps / seconds, "updates_per_s": updates / seconds, "seconds": seconds}


def run_fused(config: str, overrides: list[str], run_dir: str) -> dict:
    from decadqn_core import config as C
    from decadqn_core import presets
    from decadqn_core.curves import RunDir
    from decadqn_core.fused import FusedTrainer

    cfg = C.load(presets.resolve(config), overrides + [f"run.run_dir={run_dir}", "run.progress_bar=false"])
    run = RunDir.create(cfg, "fused")
    started = time.perf_counter()
    FusedTrainer(cfg).train(run)
    wall = time.perf_counter() - started
    return {"mode": "fused", "actors": "-", "wall_s": wall, **rates(steady(run.read_curves())),
            "summary": json.loads((run.path / "summary.json").read_text())}


def run_local(config: str, overrides: list[str], run_dir: str, actors: int) -> dict:
    sets = overrides + [f"run.run_dir={run_dir}", f"services.num_actors={actors}"]
    cmd = [str(Path(sys.executable).with_name("decadqn")), "train", "--mode", "local", "--config", config,
           "--no-progress", *[a for s in sets for a in ("--set", s)]]
    started = time.perf_counter()
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if out.returncode != 0:
        raise RuntimeError(f"local run failed:\n{out.stdout}\n{out.stderr}")
    run = sorted(Path(run_dir).glob("*-local-*"), key=os.path.getmtime)[-1]
    rows = [json.loads(l) for l in (run / "curves.jsonl").read_text().splitlines() if l.strip()]
    st = steady(rows)
    mean = lambda key: float(np.mean([r[key] for r in st if r.get(key) is not None])) if st else None
    summary = json.loads((run / "summary.json").read_text())
    return {"mode": "local", "actors": actors, "wall_s": wall, **rates(st),
            "learner_wait_frac": mean("learner_wait_frac"), "policy_lag": mean("policy_lag_mean"),
            "sample_age": summary.get("sample_age_mean"), "summary": summary}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=DEFAULT_CONFIG)
    ap.add_argument("--steps", type=int, default=40960)
    ap.add_argument("--actors", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--repeat", type=int, default=1, help="rounds of all modes, taking turns")
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    overrides = [f"train.total_timesteps={args.steps}", "train.test_interval=0", *args.overrides]
    rounds = []
    loads = []
    with tempfile.TemporaryDirectory(prefix="decadqn-e2e-") as tmp:
        for _ in range(args.repeat):
            results = [run_fused(args.config, overrides, tmp)]
            for k in args.actors:
                results.append(run_local(args.config, overrides, tmp, k))
            rounds.append(results)
            loads.append(os.getloadavg()[0])
    print(f"{args.config}, {args.steps} env steps, {args.repeat} round(s), python {platform.python_version()}, "
          f"{os.cpu_count()} CPUs, load average after each round {', '.join(f'{x:.1f}' for x in loads)}")
    print()
    print("| mode | actors | env steps/s | updates/s | vs fused (range) | learner waiting | policy lag (updates) "
          "| sample age (updates) | wall s |")
    print("|---|---|---|---|---|---|---|---|---|")
    fmt = lambda v, f: "-" if v is None else format(v, f)
    med = lambda xs: float(np.median([x for x in xs if x is not None])) if any(x is not None for x in xs) else None
    for i, first in enumerate(rounds[0]):
        runs = [r[i] for r in rounds]
        ratios = [r[i].get("env_steps_per_s", 0) / r[0]["env_steps_per_s"] for r in rounds]
        span = f" ({min(ratios):.2f}-{max(ratios):.2f})" if len(ratios) > 1 else ""
        get = lambda key, runs=runs: med([r.get(key) for r in runs])
        wait = get("learner_wait_frac")
        print(f"| {first['mode']} | {first['actors']} | {fmt(get('env_steps_per_s'), '.0f')} | "
              f"{fmt(get('updates_per_s'), '.2f')} | {med(ratios):.2f}x{span} | "
              f"{fmt(wait and 100 * wait, '.1f')}% | {fmt(get('policy_lag'), '.1f')} | "
              f"{fmt(get('sample_age'), '.0f')} | {get('wall_s'):.0f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rounds, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
