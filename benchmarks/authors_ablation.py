"""Which of the authors' choices carries their Dec-ADQN's learning (issue 31's ablation).

    .venv/bin/python benchmarks/authors_ablation.py --out docs/results/authors_ablation \
        [--steps 500000] [--seeds 3] [--variants default two_pass ...]

Each variant is our default Dec-ADQN with one of the authors' choices (adqn_rnn322.py) turned
on, plus all of them together (`algo.authors_code`), at their SMAX settings
(ql_rnn_smax.yaml: 12 envs x 128 steps, buffer 4992, first gradient step after 32 rollouts,
8 epochs, RAdam 5e-5, clip 10, shared agents with ids, rewards x10; hidden 64 on CPU), on
SMAX 3m, the seeds vmapped in one fused program. The claim it checks: one of the choices
alone closes most of the gap between our default and all of them; it would be refuted by
no single choice moving the return beyond the seeds' spread.

Measured per seed, as the issue's table: the epsilon-greedy training return (unscaled) and
win rate, the mean of the log rows in the last 40k env steps before each checkpoint step,
and the final greedy test (the run's summary). Resumable: each finished variant is kept in
OUT/results.json and skipped on a rerun; OUT/README.md is rewritten from it.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import time

REPO = Path(__file__).resolve().parents[1]

THEIR_SETTINGS = ["train.num_envs=12", "train.num_steps=128", "train.buffer_size=4992",
                  "train.learning_starts=49152", "train.num_epochs=8", "train.lr=5e-5", "train.optimizer=radam",
                  "train.max_grad_norm=10", "network.share_agent_params=true", "network.agent_id=true",
                  "run.progress_bar=false"]

# Our choices, each given explicitly: the SMAX paper presets turn the authors' code on for
# Dec-ADQN (docs/algorithms.md), and the ablation is of each of their choices on top of ours.
OURS = ["algo.authors_code=false", "network.critic_init=ours", "algo.target_u_history=taken",
        "algo.authors_optimizer=false", "algo.loss_norm=half_sum"]

VARIANTS = {
    "default": [],
    "two_pass": ["algo.authors_optimizer=true"],
    "critic_init": ["network.critic_init=authors"],
    "greedy_history": ["algo.target_u_history=greedy"],
    "loss_norm": ["algo.loss_norm=mean"],
    "all": ["algo.authors_code=true", "network.critic_init=authors", "algo.target_u_history=greedy",
            "algo.authors_optimizer=true", "algo.loss_norm=mean"],
    # Not one of theirs: the default at twice the learning rate, to test the effective-LR reading.
    "lr_2x": ["train.lr=1e-4"],
}
WHY = {
    "default": "ours (the defaults; the SMAX paper presets' Dec-ADQN before this ablation)",
    "two_pass": "one RAdam state applied twice per gradient step",
    "critic_init": "U orthogonal(0.001), observation bias 1.0",
    "greedy_history": "target U run on the greedy joint actions",
    "loss_norm": "plain MSE for U, agents' MSE averaged",
    "all": "algo.authors_code=true (all of the above)",
    "lr_2x": "default at lr 1e-4 (not theirs: the effective-LR check)",
}


def window_mean(rows, key, end, width=40_000):
    vals = [r[key] for r in rows if r.get("kind") == "train" and key in r and end - width < r["env_steps"] <= end]
    return sum(vals) / len(vals) if vals else None


def run_variant(name: str, args, out: Path) -> dict:
    run_dir = out / "runs" / name
    sets = [*THEIR_SETTINGS, f"network.hidden={args.hidden}", f"train.total_timesteps={args.steps}",
            # One greedy test (their 512 episodes), at the end only: no test slows the training.
            f"train.test_interval={args.steps}",
            f"train.num_seeds={args.seeds}", f"train.seed={args.seed}", f"run.run_dir={run_dir}",
            f"run.name={name}", *OURS, *VARIANTS[name]]
    cmd = [sys.executable, "-m", "services.cli", "train", "--mode", "fused", "--config", f"smax/{args.map}"]
    for s in sets:
        cmd += ["--set", s]
    log = out / "logs" / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    t0 = time.perf_counter()
    with open(log, "w") as f:
        rc = subprocess.run(cmd, cwd=REPO, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    wall = time.perf_counter() - t0
    if rc != 0:
        tail = "\n".join(log.read_text().splitlines()[-20:])
        raise SystemExit(f"variant {name} exited {rc}; last lines of {log}:\n{tail}")
    seeds = []
    for d in sorted(run_dir.iterdir()):
        rows = [json.loads(line) for line in (d / "curves.jsonl").read_text().splitlines()]
        summary = json.loads((d / "summary.json").read_text())
        per = {"seed": args.seed + summary.get("seed_index", 0), "dir": str(d.relative_to(out))}
        for at in args.at:
            ret = window_mean(rows, "train_return", at)
            per[f"return@{at}"] = None if ret is None else ret / args.reward_scale
            per[f"win@{at}"] = window_mean(rows, "train_win_rate", at)
        per["test_win_rate"] = summary.get("final_test_win_rate")
        ret = summary.get("final_test_return")
        per["test_return"] = None if ret is None else ret / args.reward_scale
        seeds.append(per)
    return {"variant": name, "sets": VARIANTS[name], "wall_s": round(wall, 1), "seeds": seeds}


def fmt(x, pct=False):
    if x is None:
        return "-"
    return f"{100 * x:.0f}%" if pct else f"{x:.2f}"


def write_readme(out: Path, results: dict, args, command: str) -> None:
    lines = ["# Which of the authors' choices carries their Dec-ADQN's learning (SMAX 3m)", "",
             f"Made by `{command}` (the claim and what would refute it: the script's docstring).",
             "", f"Their settings (ql_rnn_smax.yaml), hidden {args.hidden}, {args.seeds} vmapped seeds from "
             f"seed {args.seed}, {args.steps} env steps. Per seed: epsilon-greedy training return (unscaled) and "
             "win rate, the mean of the log rows of the last 40k env steps before the step; `test` is the final "
             "greedy test (the run's summary).", ""]
    head = "| variant | what | " + " | ".join(f"return@{a} | win@{a}" for a in args.at) + " | test win | wall |"
    lines += [head, "|" + "---|" * (3 + 2 * len(args.at)) + "---|"]
    for name in VARIANTS:
        r = results.get(name)
        if r is None:
            continue
        cells = []
        for a in args.at:
            rets = [s[f"return@{a}"] for s in r["seeds"]]
            wins = [s[f"win@{a}"] for s in r["seeds"]]
            mean = lambda v: None if any(x is None for x in v) else sum(v) / len(v)
            cells.append(f"{fmt(mean(rets))} ({', '.join(fmt(x) for x in rets)})")
            cells.append(f"{fmt(mean(wins), True)} ({', '.join(fmt(x, True) for x in wins)})")
        tw = [s["test_win_rate"] for s in r["seeds"]]
        lines.append(f"| {name} | {WHY[name]} | " + " | ".join(cells)
                     + f" | {', '.join(fmt(x, True) for x in tw)} | {r['wall_s'] / 60:.0f} min |")
    missing = [n for n in VARIANTS if n not in results]
    if missing:
        lines += ["", "Not run yet: " + ", ".join(missing) + " (rerun the same command: finished variants are kept)."]
    (out / "README.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "authors_ablation")
    ap.add_argument("--steps", type=int, default=500_000)
    ap.add_argument("--at", type=int, nargs="+", default=[300_000, 500_000])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--map", default="3m")
    ap.add_argument("--reward-scale", type=float, default=10.0, help="the preset's env.reward_scale, divided out")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    store = args.out / "results.json"
    results = json.loads(store.read_text()) if store.exists() else {}
    command = "python benchmarks/authors_ablation.py " + " ".join(argv if argv is not None else sys.argv[1:])
    for name in args.variants:
        if name in results:
            print(f"{name}: kept from {store}")
            continue
        print(f"{name}: running ({' '.join(VARIANTS[name]) or 'no change'})", flush=True)
        results[name] = run_variant(name, args, args.out)
        store.write_text(json.dumps(results, indent=1))
        write_readme(args.out, results, args, command)
        print(f"{name}: done in {results[name]['wall_s']:.0f} s", flush=True)
    write_readme(args.out, results, args, command)
    print((args.out / "README.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
