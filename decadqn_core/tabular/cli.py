"""`decadqn tabular`: exact DAPI with random restarts on a .dpomdp file or a matrix-game YAML."""
from __future__ import annotations

import argparse
from collections import Counter
import json
from pathlib import Path
import sys
import time

import numpy as np

from . import problems
from .dapi import CERTIFICATE_TOLERANCE, run_restarts
from .dpomdp_parser import read_dpomdp
from .errors import ProblemFileError
from .evaluation import resolve_discount
from .matrix_game import read_matrix_game
from .model import DecPOMDP


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="decadqn tabular",
        description="Exact decentralized asymmetric policy iteration (Theorem 1) from random deterministic "
                    "policies; every result is checked for person-by-person optimality by exact best responses.")
    p.add_argument("problem", help="a MADP .dpomdp file, the name of a shipped problem "
                                   f"({', '.join(problems.names())}), or a matrix game as .yaml/.yml with a "
                                   "'payoff' table")
    p.add_argument("--horizon", type=_positive_int, default=None,
                   help="planning horizon (required for .dpomdp; a matrix game defaults to 1)")
    p.add_argument("--discount", type=float, default=None, help="override the file's discount factor, in [0, 1]")
    p.add_argument("--restarts", type=_positive_int, default=20, help="random initial policies (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the restarts (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the text report")
    p.add_argument("--show-policy", action="store_true", help="also print the best policy found")
    return p


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def load_problem(path: str | Path) -> tuple[DecPOMDP, bool]:
    """(model, is_matrix_game), chosen by extension; a name that is no file but a shipped
    problem's (`dectiger`) reads the shipped file."""
    path = Path(path)
    if not path.exists() and path.parent == Path(".") and path.stem in problems.names():
        path = problems.path(path.stem)
    if path.suffix.lower() in (".yaml", ".yml"):
        return read_matrix_game(path), True
    return read_dpomdp(path), False


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        model, is_game = load_problem(args.problem)
    except (ProblemFileError, OSError) as exc:
        print(f"decadqn tabular: {exc}", file=sys.stderr)
        return 2
    horizon = args.horizon if args.horizon is not None else (1 if is_game else None)
    if horizon is None:
        print("decadqn tabular: --horizon is required for a .dpomdp problem", file=sys.stderr)
        return 2
    try:
        gamma = resolve_discount(model, args.discount)
    except ValueError as exc:
        print(f"decadqn tabular: --discount: {exc}", file=sys.stderr)
        return 2

    start = time.perf_counter()
    summary = run_restarts(model, horizon, args.restarts, seed=args.seed, discount=gamma)
    seconds = time.perf_counter() - start
    report = _report(args, model, horizon, gamma, summary, seconds)
    if args.json:
        if args.show_policy:
            report["best_policy"] = summary.best.policy.describe(model)
        print(json.dumps(report))
    else:
        print(_text(report))
        if args.show_policy:
            print("best policy (executed part):")
            print(summary.best.policy.describe(model))
    return 0


def _report(args, model, horizon, gamma, summary, seconds) -> dict:
    values = summary.values
    best = max(values)
    counts = Counter(round(v, 6) for v in values)
    return {
        "problem": str(args.problem),
        "model": model.describe(),
        "agents": model.n_agents,
        "horizon": horizon,
        "discount": gamma,
        "restarts": args.restarts,
        "seed": args.seed,
        "best_value": best,
        "best_hits": sum(1 for v in values if v >= best - 1e-6),
        "values": values,
        "value_counts": [{"value": v, "count": c} for v, c in sorted(counts.items(), reverse=True)],
        "iterations": [r.steps for r in summary.runs],
        "changes": [r.changes for r in summary.runs],
        "certified": summary.certified,
        "certified_runs": sum(r.certified for r in summary.runs),
        "certificate_tolerance": CERTIFICATE_TOLERANCE,
        "max_best_response_gap": max(r.gap for r in summary.runs),
        "seconds": seconds,
    }


def _text(r: dict) -> str:
    it = np.array(r["iterations"])
    lines = [
        f"problem: {r['problem']} ({r['model']})",
        f"horizon {r['horizon']}, discount {r['discount']:g}, {r['restarts']} restarts, seed {r['seed']}",
        f"best value: {r['best_value']:.6f} (reached by {r['best_hits']}/{r['restarts']} restarts)",
        "converged values:",
    ]
    lines += [f"  {vc['value']:>14.6f}  x{vc['count']}" for vc in r["value_counts"]]
    lines += [
        f"iterations per restart (single-agent improvement steps, including the last {r['agents']} that "
        f"confirm no agent changes): min {it.min()}, median {np.median(it):g}, max {it.max()}",
        f"certified person-by-person optimal: {r['certified_runs']}/{r['restarts']} "
        f"(exact best response of every agent within {r['certificate_tolerance']:g} of J; "
        f"largest gap {r['max_best_response_gap']:.3g})",
        f"time: {r['seconds']:.2f} s",
    ]
    return "\n".join(lines)
