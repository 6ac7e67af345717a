"""Side-by-side timing of one fused gradient step (and rollout) under config variants (issue 31).

    .venv/bin/python benchmarks/update_ab.py --algo dec_adqn --variants network.gru_products=per_step \
        network.gru_products=auto [--reps 15]

Each variant is one FusedTrainer at the authors' SMAX settings (roofline.fused_programs: the
same batch and state), compiled once; the timed calls are interleaved round-robin, so that a
noisy machine slows every variant alike, and the ratio of medians is to the first variant. A
variant is a space-free list of KEY=VALUE overrides joined by commas.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import sys

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from roofline import fused_programs, interleaved  # noqa: E402


def build(algo: str, smax_map: str, hidden: int, overrides: list[str]):
    return {name: (fn.lower(*args).compile(), args)
            for name, (fn, args) in fused_programs(algo, smax_map, hidden, overrides).items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", default="dec_adqn")
    ap.add_argument("--map", default="3m")
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--variants", nargs="+", required=True)
    args = ap.parse_args(argv)

    built = [build(args.algo, args.map, args.hidden, [o for o in v.split(",") if o]) for v in args.variants]
    med = interleaved({(i, p): call for i, b in enumerate(built) for p, call in b.items()}, args.reps)
    print(f"{args.algo}, SMAX {args.map}, hidden {args.hidden}, the authors' settings; median of {args.reps} "
          "interleaved calls; ratio: the first variant's time over this one's")
    print("| variant | program | ms | speed-up |")
    print("|---|---|---|---|")
    for i, v in enumerate(args.variants):
        for p in built[0]:
            print(f"| {v} | {p} | {med[(i, p)] * 1e3:.1f} | {med[(0, p)] / med[(i, p)]:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
