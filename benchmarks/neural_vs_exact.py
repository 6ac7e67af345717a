"""The neural algorithms on the exact problems: train each algorithm in fused mode on a
finite Dec-POMDP (the `dpomdp` env), read its greedy policy off the agent network, and
evaluate that policy exactly; beside it, the published optimum and the person-by-person
optimal (PBP) values that DAPI (Theorem 1, exact) reaches from random starts.

    .venv/bin/python benchmarks/neural_vs_exact.py --out docs/results/dpomdp.md
    .venv/bin/python benchmarks/neural_vs_exact.py --only dectiger:3 --algos dec_adqn,iql --seeds 1

Every run starts from the preset configs/smoke/dpomdp_dectiger.yaml with the problem,
horizon and rollout length (two episodes) set per problem, and `--set` overrides on top.
One process; one FusedTrainer per (problem, algorithm), whose compiled programs serve every
seed: a seed changes only the initial key (checked: the configs differ in train.seed alone).
Values are undiscounted (the published optima are), and training uses gamma = 1.
"""
from __future__ import annotations

import argparse
from collections import Counter
import json
import os
from pathlib import Path
import platform
import shlex
import statistics
import sys
import time

from decadqn_core import config as C
from decadqn_core.envs.dpomdp import load_model
from decadqn_core.envs.dpomdp_eval import neural_policy
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR
from decadqn_core.tabular.dapi import certify, run_restarts
from decadqn_core.tabular.evaluation import joint_value
from decadqn_core.tabular.problems import PUBLISHED_OPTIMA

PRESET = CONFIG_DIR / "smoke" / "dpomdp_dectiger.yaml"
PROBLEMS = (("dectiger", 3), ("dectiger", 4), ("broadcastChannel", 3), ("recycling", 3))
DISCOUNT = 1.0
KEEP = "## What it shows"
NAMES = {"dec_adqn": "Dec-ADQN", "iql": "IQL", "vdn": "VDN", "qmix": "QMIX", "qplex": "QPLEX"}


def problem_config(problem: str, horizon: int, algo: str, overrides: list[str]) -> C.Config:
    return C.load(PRESET, [f"env.problem={problem}", f"env.horizon={horizon}", f"train.num_steps={2 * horizon}",
                           f"algo.name={algo}", "run.progress_bar=false",
                           "train.test_interval=0",  # sampled tests are not needed: the value is exact
                           *overrides])


def train_seeds(cfg: C.Config, seeds: list[int], model, horizon: int) -> list[dict]:
    trainer = FusedTrainer(cfg)
    out = []
    for seed in seeds:
        seeded = C.replace(cfg, train={"seed": seed})
        assert C.to_dict(C.replace(seeded, train={"seed": cfg.train.seed})) == C.to_dict(cfg)
        trainer.cfg = seeded  # read for the initial key; the compiled programs do not depend on it
        t0 = time.perf_counter()
        result = trainer.train(progress=False)
        wall = time.perf_counter() - t0
        policy = neural_policy(trainer.agent, trainer.final_state.train.params["agent"], model, horizon)
        cert = certify(model, policy, DISCOUNT)
        out.append({"seed": seed, "value": joint_value(model, policy, DISCOUNT), "pbp": cert.certified,
                    "gap": max(cert.gaps), "wall_s": wall, "grad_steps": result["summary"]["grad_steps"],
                    "env_steps": result["summary"]["env_steps"],
                    "last_train_return": next((r["train_return"] for r in reversed(result["rows"])
                                               if r.get("train_return") is not None), None)})
    return out


def fmt(x: float) -> str:
    return f"{x:.3f}".rstrip("0").rstrip(".")


def cell(runs: list[dict]) -> str:
    vals = " / ".join(fmt(r["value"]) + ("ᴾ" if r["pbp"] else "") for r in runs)
    return f"{vals} (mean {statistics.fmean(r['value'] for r in runs):.2f})"


def markdown(results: dict, meta: dict) -> str:
    algos = meta["algos"]
    lines = [
        "# The neural algorithms on the exact problems (issue 12)",
        "",
        "Made by `benchmarks/neural_vs_exact.py` (it writes this file; nothing here is typed in by hand):",
        "",
        "```",
        meta["command"],
        "```",
        "",
        f"Machine: {meta['machine']}. Wall time {meta['wall_s'] / 60:.1f} min for everything (DAPI restarts, "
        f"{meta['n_runs']} training runs, the exact evaluations); 1-minute load average "
        f"{meta['load_start']:.1f} at the start and {meta['load_end']:.1f} at the end (2 cores: above 2 the "
        f"machine was shared and every time is stretched). {meta['load_note']}",
        "",
        f"Training: preset `configs/smoke/dpomdp_dectiger.yaml` (hidden {meta['hidden']}, "
        f"{meta['total_timesteps']} env steps, {meta['num_envs']} envs, lr {meta['lr']}, ε from 1 to "
        f"{meta['eps_finish']} over the first {meta['eps_decay']:.0%} of the steps, γ = 1), "
        f"`train.num_steps` = 2h, seeds {meta['seeds']}; overrides {meta['overrides'] or 'none'}. "
        "Each learned policy is the agents' greedy action (masked argmax of Q_i, as the trainer acts) on every "
        "observation history, evaluated exactly and undiscounted (`decadqn_core/envs/dpomdp_eval.py`).",
        "",
        "Columns: *optimum*, the published optimal value (docs/reference.md); *DAPI PBP values*, exact "
        f"decentralized asymmetric policy iteration from {meta['restarts']} random deterministic starts, "
        "every run certified person-by-person optimal: min / median / max, then every distinct value with the "
        "number of starts that ended there (value ×count); per algorithm, the exact value of each seed's "
        "learned greedy policy, "
        "marked ᴾ where that policy is itself person-by-person optimal (no agent gains by changing its "
        "policy alone: exact best responses within 1e-9), and their mean.",
        "",
        "| problem | h | optimum | DAPI PBP values | " + " | ".join(NAMES[a] for a in algos) + " |",
        "|---|---|---|---|" + "---|" * len(algos),
    ]
    for res in results.values():
        d = res["dapi"]
        counts = ", ".join(f"{fmt(v)} ×{c}" for v, c in d["counts"])
        dapi = f"{fmt(d['min'])} / {fmt(d['median'])} / {fmt(d['max'])}; all {d['distinct']}: {counts}"
        row = [res["problem"], str(res["horizon"]), fmt(res["optimum"]) if res["optimum"] is not None else "?", dapi]
        row += [cell(res["algos"][a]) if a in res["algos"] else "–" for a in algos]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Per run: seed, exact value, PBP, training wall time (s), gradient steps, last logged "
              "ε-greedy training return.", "", "| problem | h | algorithm | seed | value | PBP | wall s | "
              "grad steps | train return |", "|---|---|---|---|---|---|---|---|---|"]
    for res in results.values():
        for a in algos:
            for r in res["algos"].get(a, []):
                tr = "–" if r["last_train_return"] is None else f"{r['last_train_return']:.2f}"
                lines.append(f"| {res['problem']} | {res['horizon']} | {NAMES[a]} | {r['seed']} | {fmt(r['value'])} "
                             f"| {'yes' if r['pbp'] else 'no'} | {r['wall_s']:.1f} | {r['grad_steps']} | {tr} |")
    return "\n".join(lines) + "\n"


def parse_problem(text: str) -> tuple[str, int]:
    name, _, h = text.partition(":")
    return name, int(h)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", default="", help="problems as NAME:H,... (default: "
                   + ",".join(f"{n}:{h}" for n, h in PROBLEMS) + ")")
    p.add_argument("--algos", default=",".join(C.ALGO_NAMES))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--restarts", type=int, default=100, help="DAPI random starts per problem (default 100)")
    p.add_argument("--set", dest="overrides", action="append", default=[], help="KEY=VALUE for every run")
    p.add_argument("--out", default="", help="write the markdown table here (and a .json beside it)")
    p.add_argument("--load-note", default="", help="a sentence about what else ran on the machine")
    p.add_argument("--render", default="", help="only rewrite --out from the .json of an earlier run")
    args = p.parse_args(argv)
    if args.render:
        saved = json.loads(Path(args.render).read_text())
        write(markdown(saved["results"], saved["meta"]), saved, args.out)
        return 0
    problems = [parse_problem(x) for x in args.only.split(",")] if args.only else list(PROBLEMS)
    algos = args.algos.split(",")
    seeds = list(range(args.seeds))
    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]
    results = {}
    for problem, horizon in problems:
        model = load_model(problem)
        t0 = time.perf_counter()
        summary = run_restarts(model, horizon, args.restarts, seed=0, discount=DISCOUNT)
        values = [round(v, 6) for v in summary.values]
        assert summary.certified
        res = {"problem": problem, "horizon": horizon, "optimum": PUBLISHED_OPTIMA.get((problem, horizon)),
               "dapi": {"min": min(values), "median": statistics.median(values), "max": max(values),
                        "distinct": len(set(values)), "counts": sorted(Counter(values).items(), reverse=True),
                        "seconds": time.perf_counter() - t0},
               "algos": {}}
        print(f"{problem} h{horizon}: DAPI {res['dapi']}", flush=True)
        for algo in algos:
            cfg = problem_config(problem, horizon, algo, args.overrides)
            res["algos"][algo] = train_seeds(cfg, seeds, model, horizon)
            print(f"  {algo}: " + ", ".join(f"s{r['seed']} {r['value']:.3f}{' PBP' if r['pbp'] else ''} "
                                            f"({r['wall_s']:.0f}s)" for r in res["algos"][algo]), flush=True)
        results[f"{problem}:{horizon}"] = res
    cfg = problem_config(*problems[0], algos[0], args.overrides)
    meta = {
        "command": shlex.join([".venv/bin/python", "benchmarks/neural_vs_exact.py",
                               *(argv if argv is not None else sys.argv[1:])]),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs ({platform.processor() or platform.platform()}), "
                   f"JAX on CPU",
        "wall_s": time.perf_counter() - t_start, "n_runs": len(problems) * len(algos) * len(seeds),
        "load_note": args.load_note, "load_start": load_start, "load_end": os.getloadavg()[0],
        "algos": algos, "seeds": seeds, "restarts": args.restarts,
        "overrides": ", ".join(f"`{o}`" for o in args.overrides), "hidden": cfg.network.hidden,
        "total_timesteps": cfg.train.total_timesteps, "num_envs": cfg.train.num_envs, "lr": cfg.train.lr,
        "eps_finish": cfg.train.eps_finish, "eps_decay": cfg.train.eps_decay,
    }
    write(markdown(results, meta), {"meta": meta, "results": results}, args.out)
    return 0


def write(text: str, saved: dict, out: str) -> None:
    print(text)
    if not out:
        return
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A hand-written reading of the numbers ("## What it shows" to the end) is kept.
    old = path.read_text() if path.exists() else ""
    if KEEP in old:
        text += "\n" + old[old.index(KEEP):]
    path.write_text(text)
    path.with_suffix(".json").write_text(json.dumps(saved, indent=1, default=str))


if __name__ == "__main__":
    raise SystemExit(main())
