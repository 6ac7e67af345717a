"""Theorem 1 as an experiment: train the tabular, sample-based Dec-ADQN until it has converged
(an exact fixed-point residual under a stated tolerance, one greedy policy over the last
snapshots) or reaches its cap, then ask of every converged seed whether its policy is
person-by-person optimal (exact best responses). IQL, whose fixed points carry no such
guarantee, beside it.

    .venv/bin/python benchmarks/theorem1.py [--seeds 5] [--problems dectiger:3 ...] \
        [--out docs/results/theorem1]

Claim: every converged Dec-ADQN seed is PBP. Refuted by one converged, non-PBP seed (its
certificate, which agent gains and by how much, is printed). Seeds that reach the cap are
reported as not converged, never as results about PBP. The residual is measured under the
epsilon-greedy behaviour the updates sample (decadqn_core/tabular/fixed_point.py), and the
gap between that projection and the theorem's (under pi itself) is reported per problem.
Resumable: each finished (problem, algorithm) is kept in OUT/results.json.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# (The shipped example.dpomdp fails the strict reader: an action index out of range at line 199.)
DEFAULT_PROBLEMS = ["climb:1", "penalty:1", "dectiger:2", "dectiger:3", "dectiger:4", "broadcastChannel:3",
                    "recycling:3"]
GAMES = {"climb": [[11, -30, 0], [-30, 7, 6], [0, 0, 5]],
         "penalty": [[10, 0, -10], [0, 2, 0], [-10, 0, 10]]}


def load(name: str):
    from decadqn_core.tabular import problems
    from decadqn_core.tabular.dpomdp_parser import read_dpomdp
    from decadqn_core.tabular.matrix_game import matrix_game

    if name in GAMES:
        return matrix_game(GAMES[name])
    return read_dpomdp(problems.path(name))


def optimum(model, horizon: int, restarts: int = 50) -> float:
    """The best PBP value DAPI finds from random starts (the published optimum where known)."""
    from decadqn_core.tabular.dapi import run_restarts

    return max(run_restarts(model, horizon, restarts, seed=0).values)


def one(problem: str, algo: str, seeds: int, args) -> dict:
    from decadqn_core.tabular.dapi import value_scale
    from decadqn_core.tabular.evaluation import resolve_discount
    from decadqn_core.tabular.fixed_point import greedy_gaps, projection_gap
    from decadqn_core.tabular.sample_learner import TabularLearner, TabularSettings

    name, horizon = problem.split(":")
    horizon = int(horizon)
    model = load(name)
    best = optimum(model, horizon)
    rows = []
    gap = None
    for seed in range(seeds):
        s = TabularSettings(algo=algo, eps_floor=args.eps_floor, max_episodes=args.max_episodes, seed=seed,
                            tol=args.tol)
        t0 = time.perf_counter()
        run = TabularLearner(model, horizon, s).run()
        if algo == "dec_adqn" and gap is None:
            gap = projection_gap(model, run.policy, s.eps_floor)
        fp_gaps = greedy_gaps(model, run.policy, s.eps_floor) if algo == "dec_adqn" else None
        scale = value_scale(model, horizon, resolve_discount(model, None))
        # Tables within δ of the exact ones pick actions within 2δ of the best: a smaller gap
        # is below what the stated tolerance resolves.
        rows.append({"seed": seed, "converged": run.converged, "pbp": run.pbp, "value": run.value,
                     "eps_greedy": None if fp_gaps is None else max(fp_gaps) <= 2 * args.tol * scale + 1e-9,
                     "eps_greedy_gaps": fp_gaps,
                     "optimal": abs(run.value - best) <= 1e-3 * max(1.0, abs(best)), "gains": list(run.gains),
                     "episodes": run.episodes, "env_steps": run.env_steps, "updates": run.updates,
                     "residual": run.snapshots[-1].residual if run.snapshots else None,
                     "curve": [[x.env_steps, x.residual, x.value] for x in run.snapshots],
                     "wall_s": round(time.perf_counter() - t0, 1)})
        print(f"  {problem} {algo} seed {seed}: {'converged' if run.converged else 'cap'} at {run.env_steps} env "
              f"steps, value {run.value:.3f}, {'PBP' if run.pbp else 'not PBP: gains ' + str(run.gains)}", flush=True)
    return {"problem": problem, "algo": algo, "optimum": best,
            "value_scale": value_scale(model, horizon, resolve_discount(model, None)),
            "projection_gap_at_floor": gap, "seeds": rows}


def _greedy_cell(algo: str, conv: list) -> str:
    return "-" if algo != "dec_adqn" else f"{sum(bool(x['eps_greedy']) for x in conv)}/{len(conv)}"


def markdown(results: dict, args, command: str) -> str:
    lines = ["# Theorem 1 as a test: converged Dec-ADQN seeds and PBP", "",
             f"Made by `{command}` (benchmarks/theorem1.py: the claim and what refutes it are in its docstring).", "",
             f"Tabular, sample-based learners (decadqn_core/tabular/sample_learner.py): epsilon decays from 1 to "
             f"{args.eps_floor} over 20k episodes, then stays; converged = the exact fixed-point residual (under "
             f"that behaviour) at most {args.tol} x the problem's value scale on every cell reached with "
             "probability >= 1e-3, and one greedy policy over the last 5 snapshots (Dec-ADQN); for IQL, "
             "which has no exact fixed point to compare with, the tables' largest change between snapshots "
             f"under the same tolerance. Cap: {args.max_episodes} episodes.", "",
             "Columns: *PBP among converged*, what Theorem 1 predicts; *greedy at the floor*, whether the "
             "converged policy is greedy in the exact projection under the epsilon-greedy behaviour, to within "
             "twice the tolerance (tables within delta of exact pick actions within 2 delta of the best: the "
             "fixed-point condition the sampled updates meet, fixed_point.greedy_gaps); *gap*, the "
             "largest difference between that projection and the theorem's (under pi) for the first seed's "
             "policy. A converged seed that is greedy at the floor but not PBP is the floor's doing, not a "
             "counterexample to Theorem 1, whose projection is under pi itself.", "",
             "| problem | algorithm | seeds | converged | PBP among converged | greedy at the floor | optimal | "
             "env steps to converge (median) | values | gap |", "|---|---|---|---|---|---|---|---|---|---|"]
    counter = []
    for key in sorted(results):
        r = results[key]
        seeds = r["seeds"]
        conv = [x for x in seeds if x["converged"]]
        steps = sorted(x["env_steps"] for x in conv)
        med = steps[len(steps) // 2] if steps else "-"
        vals = ", ".join(f"{x['value']:.2f}{'ᴾ' if x['pbp'] else ''}{'' if x['converged'] else '~'}" for x in seeds)
        gap = r["projection_gap_at_floor"]
        lines.append(f"| {r['problem']} | {r['algo']} | {len(seeds)} | {len(conv)} | "
                     f"{sum(x['pbp'] for x in conv)}/{len(conv)} | "
                     f"{_greedy_cell(r['algo'], conv)} | {sum(x['optimal'] for x in seeds)} | {med} | "
                     f"{vals} | {'-' if gap is None else f'{gap:.3g}'} |")
        for x in conv:
            if not x["pbp"]:
                why = ("" if r["algo"] != "dec_adqn" else
                       f"; greedy in the floor's projection to within {max(x['eps_greedy_gaps']):.3g} (<= twice the "
                       "tolerance: the floor's and the tolerance's doing)" if x["eps_greedy"] else
                       "; NOT greedy in the floor's projection beyond twice the tolerance: a counterexample")
                counter.append(f"* {r['problem']} {r['algo']} seed {x['seed']}: value {x['value']:.3f}, "
                               f"best-response gains {[round(g, 3) for g in x['gains']]}{why}")
    lines += ["", "Values: ᴾ PBP, ~ not converged (cap reached).", ""]
    lines += ["## Converged and not PBP", ""] + (counter or ["None."]) + [""]
    return "\n".join(lines)


def plot(results: dict, out: Path) -> Path | None:
    """The residual (common cells' max, log scale) and the exact value against env steps,
    the first two seeds of every Dec-ADQN problem."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in sorted(results) if results[k]["algo"] == "dec_adqn"]
    if not keys:
        return None
    fig, axes = plt.subplots(2, len(keys), figsize=(3.2 * len(keys), 5.5), squeeze=False)
    for j, key in enumerate(keys):
        r = results[key]
        for x in r["seeds"][:2]:
            curve = [c for c in x["curve"] if c[1] is not None]
            if not curve:
                continue
            steps = [c[0] for c in curve]
            axes[0][j].semilogy(steps, [max(c[1], 1e-6) for c in curve], label=f"seed {x['seed']}")
            axes[1][j].plot(steps, [c[2] for c in curve], label=f"seed {x['seed']}")
        axes[0][j].axhline(0.01 * r["value_scale"], color="k", lw=0.8, ls="--")  # the tolerance
        axes[1][j].axhline(r["optimum"], color="k", lw=0.8, ls="--")  # DAPI's best
        axes[0][j].set_title(r["problem"], fontsize=9)
        axes[1][j].set_xlabel("env steps", fontsize=8)
    axes[0][0].set_ylabel("residual (common cells' max)")
    axes[1][0].set_ylabel("exact value J(greedy)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path = out / "residual.png"
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problems", nargs="+", default=DEFAULT_PROBLEMS, help="NAME:HORIZON (a shipped problem "
                    "or climb/penalty)")
    ap.add_argument("--algos", nargs="+", default=["dec_adqn", "iql"], choices=["dec_adqn", "iql"])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--eps-floor", type=float, default=0.1)
    ap.add_argument("--tol", type=float, default=0.01)
    ap.add_argument("--max-episodes", type=int, default=1_000_000)
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "theorem1")
    ap.add_argument("--report-only", action="store_true", help="rewrite README and plot from results.json")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    store = args.out / "results.json"
    results = json.loads(store.read_text()) if store.exists() else {}
    command = "python benchmarks/theorem1.py " + " ".join(argv if argv is not None else sys.argv[1:])
    started = time.perf_counter()
    for problem in ([] if args.report_only else args.problems):
        for algo in args.algos:
            key = f"{problem}/{algo}"
            if key in results:
                print(f"{key}: kept from {store}")
                continue
            print(f"{key}: running", flush=True)
            results[key] = one(problem, algo, args.seeds, args)
            store.write_text(json.dumps(results))
            (args.out / "README.md").write_text(markdown(results, args, command))
    text = markdown(results, args, command)
    if plot(results, args.out) is not None:
        text += "\n![residual and value against env steps](residual.png)\n\nTop: the residual on the common " \
                "cells (dashed: the tolerance); bottom: the exact value of the greedy policy (dashed: DAPI's best " \
                "of 50 starts), the first two seeds of each problem.\n"
    (args.out / "README.md").write_text(text)
    print(text)
    print(f"this invocation: {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
