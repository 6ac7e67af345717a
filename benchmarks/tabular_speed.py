"""Wall-clock of exact DAPI with restarts (issue 3). Prints a Markdown table.

    .venv/bin/python benchmarks/tabular_speed.py
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import platform
import time

import numpy as np

from decadqn_core.tabular import problems
from decadqn_core.tabular.dapi import run_restarts
from decadqn_core.tabular.dpomdp_parser import read_dpomdp

PROBLEMS = problems.path("dectiger").parent  # the shipped problem files
CASES = [("dectiger", 4, 100), ("broadcastChannel", 5, 100), ("dectiger", 5, 100), ("recycling", 5, 100)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--problems", type=Path, default=PROBLEMS, help="folder with the .dpomdp files")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print(f"numpy {np.__version__}, python {platform.python_version()}, {os.cpu_count()} CPUs, seed {args.seed}")
    print()
    print("| problem | horizon | discount | restarts | best J | runs reaching best | certified | "
          "median steps | seconds |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, horizon, restarts in CASES:
        model = read_dpomdp(args.problems / f"{name}.dpomdp")
        start = time.perf_counter()
        summary = run_restarts(model, horizon, restarts, seed=args.seed, discount=1.0)
        seconds = time.perf_counter() - start
        values = np.array(summary.values)
        best = values.max()
        print(f"| {name} | {horizon} | 1 | {restarts} | {best:.6f} | {int((values >= best - 1e-6).sum())} | "
              f"{sum(r.certified for r in summary.runs)}/{restarts} | "
              f"{np.median([r.steps for r in summary.runs]):g} | {seconds:.2f} |")


if __name__ == "__main__":
    main()
