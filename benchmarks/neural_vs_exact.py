"""The neural algorithms on the exact problems: train each algorithm in fused mode on a
finite Dec-POMDP (the `dpomdp` env), read its greedy policy off the agent network, and
evaluate that policy exactly; beside it, the published optimum and the person-by-person
optimal (PBP) values that DAPI (Theorem 1, exact) reaches from random starts.

    .venv/bin/python benchmarks/neural_vs_exact.py --out docs/results/dpomdp.md
    .venv/bin/python benchmarks/neural_vs_exact.py --only dectiger:3 --algos dec_adqn,iql --seeds 2

Every run starts from the preset configs/smoke/dpomdp_dectiger.yaml with the problem,
horizon and rollout length (two episodes) set per problem, and `--set` overrides on top.
One FusedTrainer per (problem, algorithm), whose compiled programs serve every seed.
A run is SNAPSHOTS log chunks long (total_timesteps is set to that many whole chunks:
nothing is cut or overshot); after each chunk the greedy policy is read and evaluated
exactly, and a seed counts as converged when its last `--last` snapshots (all after ε
reached its floor) have one value.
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
from decadqn_core.envs.dpomdp_eval import GreedyTables
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR
from decadqn_core.tabular.dapi import certify, run_restarts
from decadqn_core.tabular.evaluation import joint_value
from decadqn_core.tabular.problems import PUBLISHED_OPTIMA

PRESET = CONFIG_DIR / "smoke" / "dpomdp_dectiger.yaml"
PROBLEMS = (("dectiger", 3), ("dectiger", 4), ("broadcastChannel", 3), ("broadcastChannel", 4),
            ("recycling", 3), ("recycling", 4))
SNAPSHOTS = 20  # log chunks per run; the last --last of them decide "converged"
CHUNK_ITERATIONS = 24  # rollouts per chunk
NUM_ENVS = 16  # the preset's, set explicitly: a run's length is counted from it
DISCOUNT = 1.0
KEEP = "## What it shows"
NAMES = {"dec_adqn": "Dec-ADQN", "iql": "IQL", "vdn": "VDN", "qmix": "QMIX", "qplex": "QPLEX"}
# Rows beside the algorithms: (label, algo.name, overrides). The preset's Dec-ADQN U has one
# hidden mixer layer (it can represent a reward of state and joint action together); the
# additive U (mixer_layers 0: f(history) + g(state) + sum_i h_i(u_i)) is the ablation.
VARIANTS = {"dec_adqn_additive": ("Dec-ADQN, additive U (ablation)", "dec_adqn", ["network.mixer_layers=0"])}
OPTIMUM_TOL = 1e-3


def label(name: str) -> str:
    return VARIANTS[name][0] if name in VARIANTS else NAMES[name]


def chunk_env_steps(horizon: int) -> int:
    return CHUNK_ITERATIONS * NUM_ENVS * 2 * horizon  # two episodes a rollout


def problem_config(problem: str, horizon: int, name: str, overrides: list[str]) -> C.Config:
    algo, extra = (VARIANTS[name][1], VARIANTS[name][2]) if name in VARIANTS else (name, [])
    per_chunk = chunk_env_steps(horizon)
    return C.load(PRESET, [f"env.problem={problem}", f"env.horizon={horizon}", f"train.num_steps={2 * horizon}",
                           f"algo.name={algo}", "run.progress_bar=false", f"train.num_envs={NUM_ENVS}",
                           f"train.log_interval={per_chunk}", f"train.total_timesteps={SNAPSHOTS * per_chunk}",
                           "train.test_interval=0",  # sampled tests are not needed: the value is exact
                           *extra, *overrides])


def train_seeds(cfg: C.Config, seeds: list[int], model, horizon: int, optimum: float | None,
                last: int) -> list[dict]:
    """Per seed: its final policy's exact value, PBP certificate and every snapshot's value.
    One FusedTrainer serves every seed: a seed changes only the initial key (checked: the
    configs differ in train.seed alone). Seeds one after another, as the table in
    docs/results/dpomdp.md was made (vmapped seeds no longer hang: docs/algorithms.md)."""
    trainer = FusedTrainer(cfg)
    tables = GreedyTables(trainer.agent, model, horizon)
    out = []
    for seed in seeds:
        seeded = C.replace(cfg, train={"seed": seed})
        assert C.to_dict(C.replace(seeded, train={"seed": cfg.train.seed})) == C.to_dict(cfg)
        trainer.cfg = seeded  # read for the initial key; the compiled programs do not depend on it
        snapshots: list[float] = []

        def on_chunk(state, into=snapshots):
            policy = tables.policy(state.train.params["agent"])
            into.append(joint_value(model, policy, DISCOUNT))

        t0 = time.perf_counter()
        res = trainer.train(progress=False, on_chunk=on_chunk)
        wall = time.perf_counter() - t0
        policy = tables.policy(trainer.final_state.train.params["agent"])
        cert = certify(model, policy, DISCOUNT)
        value = joint_value(model, policy, DISCOUNT)
        assert abs(value - snapshots[-1]) < 1e-9  # the last snapshot is the final policy
        tail = snapshots[-last:]
        out.append({"seed": seed, "value": value, "pbp": cert.certified, "gap": max(cert.gaps),
                    "optimal": optimum is not None and value >= optimum - OPTIMUM_TOL,
                    "converged": max(tail) - min(tail) < 1e-9, "last": tail, "snapshots": snapshots,
                    "wall_s": wall, "grad_steps": res["summary"]["grad_steps"],
                    "env_steps": res["summary"]["env_steps"],
                    "last_train_return": next((r["train_return"] for r in reversed(res["rows"])
                                               if r.get("train_return") is not None), None)})
    return out


def fmt(x: float) -> str:
    return f"{x:.3f}".rstrip("0").rstrip(".")


def seed_value(r: dict) -> str:
    return fmt(r["value"]) + ("ᴾ" if r["pbp"] else "") + ("" if r["converged"] else "~")


def cell(runs: list[dict]) -> str:
    n = len(runs)
    pbp, opt = sum(r["pbp"] for r in runs), sum(r["optimal"] for r in runs)
    return (f"PBP {pbp}/{n}, opt {opt}/{n}, median {fmt(statistics.median(r['value'] for r in runs))}: "
            + " / ".join(seed_value(r) for r in runs))


def tally(results: dict, name: str) -> tuple[int, int, int, int]:
    runs = [r for res in results.values() for r in res["algos"].get(name, [])]
    return (sum(r["pbp"] for r in runs), sum(r["optimal"] for r in runs), sum(r["converged"] for r in runs),
            len(runs))


def markdown(results: dict, meta: dict) -> str:
    algos = meta["algos"]
    lines = [
        "# The neural algorithms on the exact problems",
        "",
        "Made by `benchmarks/neural_vs_exact.py` (it writes this file; nothing here is typed in by hand):",
        "",
        "```",
        meta["command"],
        "```",
        "",
        f"Machine: {meta['machine']}. Wall time {meta['wall_s'] / 60:.1f} min for everything (DAPI restarts, "
        f"{meta['n_runs']} training runs, the exact evaluations of {meta['snapshots']} snapshots each); "
        f"1-minute load average {meta['load_start']:.1f} at the start and {meta['load_end']:.1f} at the end "
        f"(2 cores: above 2 the machine was shared and every time is stretched). {meta['load_note']}",
        "",
        f"Training: preset `configs/smoke/dpomdp_dectiger.yaml` (hidden {meta['hidden']}, "
        f"{meta['num_envs']} envs, lr {meta['lr']}, ε from 1 to {meta['eps_finish']} over the first "
        f"{meta['eps_decay']:.0%} of the steps, γ = 1), `train.num_steps` = 2h, {meta['snapshots']} log chunks "
        f"of {CHUNK_ITERATIONS} rollouts a run ({', '.join(meta['env_steps'])} env steps, as run: every "
        f"summary says so), seeds {meta['seeds']}; overrides {meta['overrides'] or 'none'}. "
        f"**Dec-ADQN's U** is the preset's: {meta['critic']}; the ablation row uses the additive U "
        "(`network.mixer_layers=0`: U = f(history) + g(state) + Σ_i h_i(u_i), which cannot represent a reward "
        "of the hidden state and the joint action together). "
        "Each learned policy is the agents' greedy action (masked argmax of Q_i, as the trainer acts) on every "
        "observation history, evaluated exactly and undiscounted (`decadqn_core/envs/dpomdp_eval.py`).",
        "",
        "Columns: *optimum*, the published optimal value (docs/reference.md); *DAPI PBP values*, exact "
        f"decentralized asymmetric policy iteration from {meta['restarts']} random deterministic starts, "
        "every run certified person-by-person optimal: min / median / max, then every distinct value with the "
        "number of starts that ended there (value ×count). Per algorithm: how many seeds' final policy is PBP "
        "(no agent gains by changing its policy alone: exact best responses within 1e-9), how many reach the "
        f"optimum (within {OPTIMUM_TOL}), the median exact value, then each seed's value, marked ᴾ where PBP "
        f"and ~ where **not converged** (its last {meta['last']} snapshots have more than one value).",
        "",
        "## Rates over all problems",
        "",
        "| algorithm | final policy PBP | at the optimum | converged |",
        "|---|---|---|---|",
    ]
    for a in algos:
        pbp, opt, conv, n = tally(results, a)
        lines.append(f"| {label(a)} | {pbp}/{n} ({pbp / n:.0%}) | {opt}/{n} ({opt / n:.0%}) | {conv}/{n} |")
    lines += ["", "## Per problem", "",
              "| problem | h | optimum | DAPI PBP values | " + " | ".join(label(a) for a in algos) + " |",
              "|---|---|---|---|" + "---|" * len(algos)]
    for res in results.values():
        d = res["dapi"]
        counts = ", ".join(f"{fmt(v)} ×{c}" for v, c in d["counts"])
        dapi = f"{fmt(d['min'])} / {fmt(d['median'])} / {fmt(d['max'])}; all {d['distinct']}: {counts}"
        row = [res["problem"], str(res["horizon"]), fmt(res["optimum"]) if res["optimum"] is not None else "?", dapi]
        row += [cell(res["algos"][a]) if a in res["algos"] else "–" for a in algos]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", f"## Per seed: the last {meta['last']} snapshots", "",
              "Exact value of the greedy policy after each of the last log chunks (oldest first, compressed as "
              "value ×repeats), then the final policy's PBP certificate, the seeds' shared training wall time "
              "(s, the first seed's includes compiling), gradient and env steps, and the last logged ε-greedy "
              "training return.", "",
              "| problem | h | algorithm | seed | last snapshots | final | PBP | converged | wall s | grad steps "
              "| env steps | train return |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for res in results.values():
        for a in algos:
            for r in res["algos"].get(a, []):
                tr = "–" if r["last_train_return"] is None else f"{r['last_train_return']:.2f}"
                lines.append(f"| {res['problem']} | {res['horizon']} | {label(a)} | {r['seed']} | "
                             f"{runs_of(r['last'])} | {fmt(r['value'])} | {'yes' if r['pbp'] else 'no'} | "
                             f"{'yes' if r['converged'] else '**no**'} | {r['wall_s']:.1f} | {r['grad_steps']} | "
                             f"{r['env_steps']} | {tr} |")
    return "\n".join(lines) + "\n"


def runs_of(values: list[float]) -> str:
    """[a, a, b, a] -> 'a ×2, b, a' (consecutive repeats)."""
    out: list[list] = []
    for v in values:
        if out and abs(out[-1][0] - v) < 1e-9:
            out[-1][1] += 1
        else:
            out.append([v, 1])
    return ", ".join(fmt(v) + (f" ×{c}" if c > 1 else "") for v, c in out)


def parse_problem(text: str) -> tuple[str, int]:
    name, _, h = text.partition(":")
    return name, int(h)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", default="", help="problems as NAME:H,... (default: "
                   + ",".join(f"{n}:{h}" for n, h in PROBLEMS) + ")")
    p.add_argument("--algos", default=",".join(["dec_adqn", *VARIANTS, *[a for a in C.ALGO_NAMES if a != "dec_adqn"]]),
                   help=f"algorithms and variants ({', '.join(VARIANTS)})")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--last", type=int, default=10, help="snapshots that must agree for 'converged' (default 10)")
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
    if not 1 <= args.last <= SNAPSHOTS:
        p.error(f"--last must be in 1..{SNAPSHOTS}")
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
        optimum = PUBLISHED_OPTIMA.get((problem, horizon))
        res = {"problem": problem, "horizon": horizon, "optimum": optimum,
               "dapi": {"min": min(values), "median": statistics.median(values), "max": max(values),
                        "distinct": len(set(values)), "counts": sorted(Counter(values).items(), reverse=True),
                        "seconds": time.perf_counter() - t0},
               "algos": {}}
        print(f"{problem} h{horizon}: DAPI {res['dapi']}", flush=True)
        for algo in algos:
            cfg = problem_config(problem, horizon, algo, args.overrides)
            res["algos"][algo] = train_seeds(cfg, seeds, model, horizon, optimum, args.last)
            print(f"  {label(algo)}: " + ", ".join(seed_value(r) for r in res["algos"][algo])
                  + f" ({res['algos'][algo][0]['wall_s']:.0f}s)", flush=True)
        results[f"{problem}:{horizon}"] = res
    cfg = problem_config(*problems[0], "dec_adqn", args.overrides)
    n = cfg.network
    meta = {
        "command": shlex.join([".venv/bin/python", "benchmarks/neural_vs_exact.py",
                               *(argv if argv is not None else sys.argv[1:])]),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs ({platform.processor() or platform.platform()}), "
                   f"JAX on CPU",
        "wall_s": time.perf_counter() - t_start, "n_runs": len(problems) * len(algos) * args.seeds,
        "load_note": args.load_note, "load_start": load_start, "load_end": os.getloadavg()[0],
        "algos": algos, "seeds": seeds, "restarts": args.restarts,
        "overrides": ", ".join(f"`{o}`" for o in args.overrides), "hidden": n.hidden,
        "num_envs": cfg.train.num_envs, "lr": cfg.train.lr, "snapshots": SNAPSHOTS, "last": args.last,
        "eps_finish": cfg.train.eps_finish, "eps_decay": cfg.train.eps_decay,
        "env_steps": sorted({f"h{h}: {SNAPSHOTS * chunk_env_steps(h)}" for _, h in problems}),
        "critic": (f"`network.mixer_layers={n.mixer_layers}` hidden mixer layer(s) of width "
                   f"{n.mixer_hidden or '64·(N+1)'}, `action_into_rnn={n.action_into_rnn}`"),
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
