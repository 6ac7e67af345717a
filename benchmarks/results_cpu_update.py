"""Redo some (task, algorithm) cells of docs/results/cpu with new runs, and the comparison that
depends on them, without the original sweep directory: the other cells' per-seed finals are
read from docs/results/cpu/results.json (what `decadqn report` wrote), the new ones from a
sweep directory of the same sweep file run with `--only`.

    decadqn sweep configs/sweeps/results_cpu.yaml --out runs/sweeps/results_cpu_redo \
        --only '^(3m|2s3z)/dec_adqn/' --local-cpus 1 --concurrency 1
    .venv/bin/python benchmarks/results_cpu_update.py runs/sweeps/results_cpu_redo \
        --out docs/results/cpu/dec_adqn_smax_redo.md

Normalisation as the report's: a task whose reference is the best final score in the report
gets it again from the merged scores; random policy values are kept. The aggregate is
rliable's IQM with 95% stratified-bootstrap intervals and P(Dec-ADQN > X), as in the report
(services/observe/robust_stats.py), same reps and seed.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def new_finals(sweep_dir: Path, metric_of: dict) -> dict:
    """{task: {algo: {seed: final}}} of the finished runs in sweep_dir."""
    out: dict = {}
    for summary in sorted(sweep_dir.glob("*/*/seed*/summary.json")):
        task, algo, seed = summary.parts[-4], summary.parts[-3], summary.parts[-2][len("seed"):]
        s = json.loads(summary.read_text())
        if not s.get("completed", True):
            continue
        metric = metric_of[task]
        out.setdefault(task, {}).setdefault(algo, {})[seed] = float(s[f"final_{metric}"])
    return out


def main(argv=None) -> int:
    from services.observe.robust_stats import aggregate

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sweep_dir", type=Path)
    ap.add_argument("--results", type=Path, default=REPO / "docs" / "results" / "cpu" / "results.json")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    old = json.loads(args.results.read_text())
    robust = old["robust"]
    tasks = sorted(robust["tasks"])
    metric_of = {t: robust["tasks"][t]["metric"] for t in tasks}
    fresh = new_finals(args.sweep_dir, metric_of)
    raw = {t: {a: dict(v["seeds"]) for a, v in old["results"][t].items()} for t in tasks}
    changed = []
    for t, algos in fresh.items():
        for a, seeds in algos.items():
            changed.append((t, a, dict(raw[t][a]), seeds))
            raw[t][a] = seeds
    algos = sorted(raw[tasks[0]])
    matrices = {a: np.zeros((3, len(tasks))) for a in algos}
    for j, t in enumerate(tasks):
        info = robust["tasks"][t]
        lo, hi = info["random"], info["reference"]
        if info["reference_source"].startswith("best final score"):
            hi = max(max(v.values()) for v in raw[t].values())
        for a in algos:
            vals = [raw[t][a][k] for k in sorted(raw[t][a])]
            matrices[a][:, j] = [(x - lo) / (hi - lo) for x in vals]
    pairs = [("dec_adqn", a) for a in algos if a != "dec_adqn"]
    agg = aggregate(matrices, tasks, robust["reps"], robust["seed"], pairs)
    earlier = old["robust"].get("aggregate")
    before = earlier.get("iqm", {}) if isinstance(earlier, dict) else {}
    lines = [f"# Dec-ADQN's cells of the CPU comparison, again ({', '.join(sorted({t for t, *_ in changed}))})", "",
             f"Made by `python benchmarks/results_cpu_update.py {args.sweep_dir} --out {args.out}` after "
             f"`decadqn sweep configs/sweeps/results_cpu.yaml --out {args.sweep_dir} --only '^(3m|2s3z)/dec_adqn/' "
             "--local-cpus 1 --concurrency 1` (the other cells: results.json of the report).", "",
             "| task (metric) | algorithm | before (per seed) | now (per seed) |", "|---|---|---|---|"]
    for t, a, was, now in changed:
        fmt = lambda d: ", ".join(f"{d[k]:.3f}" for k in sorted(d))  # noqa: E731
        lines.append(f"| {t} ({metric_of[t]}) | {a} | {np.mean(list(was.values())):.3f} ({fmt(was)}) | "
                     f"{np.mean(list(now.values())):.3f} ({fmt(now)}) |")
    lines += ["", "Normalised IQM over the five tasks [95% CI], with the new cells:", "",
              "| " + " | ".join(algos) + " |", "|" + "---|" * len(algos),
              "| " + " | ".join(f"{agg['iqm'][a]['value']:.2f} [{agg['iqm'][a]['ci'][0]:.2f}, "
                                f"{agg['iqm'][a]['ci'][1]:.2f}]" for a in algos) + " |", ""]
    if before:
        lines += ["Before: " + ", ".join(f"{a} {before[a]['value']:.2f}" for a in algos if a in before), ""]
    lines += ["P(Dec-ADQN > X) [95% CI]: " + "; ".join(
        f"{p['y']} {p['value']:.2f} [{p['ci'][0]:.2f}, {p['ci'][1]:.2f}]" for p in agg["probability_of_improvement"]),
        ""]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
