"""Our Dec-ADQN beside the authors' own script, learning curves at equal env steps (issue 31).

    .venv/bin/python benchmarks/vs_authors.py --authors PATH [--maps 3m 2s3z] [--seeds 3] \
        [--steps 1000000] [--sides authors ours authors_code] [--out docs/results/vs_authors]

PATH is the authors' `adqn_rnn322.py` or the folder that holds it (their fork's
`baselines/QLearning`, with its `config/`); nothing of it is imported or copied here. It runs
unchanged in a subprocess whose `wandb.init`/`wandb.log` are replaced by a recorder before the
script starts (with WANDB_MODE=disabled it reports nothing), with hydra overrides for the map,
the hidden size, the length, the seeds and the greedy test interval; it needs `make bench-deps`.

Ours runs as `decadqn train --mode fused` at their settings (ql_rnn_smax.yaml: 12 envs x 128
steps, buffer 4992, first update after 32 rollouts, 8 epochs, RAdam 5e-5, clip 10, shared
agents with ids, rewards x10), the seeds vmapped as theirs are, with our greedy test at the
same env steps as theirs (their TEST_INTERVAL is a fraction of updates; ours is set to the
same number of env steps): 512 greedy episodes each side. `ours` is our default, `authors_code`
ours with algo.authors_code=true.

The claim: our default's greedy win rate at the last common test is within the 95% interval
of the authors' (IQM over seeds, stratified bootstrap); refuted when it falls outside.
Resumable: each finished process (a seed of theirs; ours' vmapped seeds, or one with --per-seed)
is kept in OUT/results.json at once and skipped on a rerun.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

STEPS_PER_ROLLOUT = 12 * 128
THEIR_SETTINGS = ["train.num_envs=12", "train.num_steps=128", "train.buffer_size=4992",
                  "train.learning_starts=49152", "train.num_epochs=8", "train.lr=5e-5", "train.optimizer=radam",
                  "train.max_grad_norm=10", "network.share_agent_params=true", "network.agent_id=true",
                  "train.test_episodes=512", "run.progress_bar=false"]
SIDES = {"ours": [], "authors_code": ["algo.authors_code=true"],
         # The two loss-side semantics of their script that authors_code left out (config.py):
         "authors_code_done_reset": ["algo.authors_code=true", "algo.recurrent_reset=done"],
         "authors_code_time_terminal": ["algo.authors_code=true", "algo.time_limit=terminal"],
         "authors_code_both": ["algo.authors_code=true", "algo.recurrent_reset=done", "algo.time_limit=terminal"]}

# Runs the authors' script as __main__ with wandb's two calls recorded to a JSON-lines file.
RECORDER = """
import json, os, runpy, sys
import numpy as np
import wandb
out = open(os.environ["VS_AUTHORS_LOG"], "a")
class _Run:
    def __getattr__(self, name):
        return lambda *a, **k: None
def _init(*a, **k):
    return _Run()
def _log(metrics, *a, **k):
    row = {}
    for key, v in metrics.items():
        try:
            row[key] = float(np.asarray(v))
        except (TypeError, ValueError):
            pass
    out.write(json.dumps(row) + "\\n")
    out.flush()
wandb.init, wandb.log = _init, _log
script = sys.argv[1]
sys.argv = [script] + sys.argv[2:]
sys.path.insert(0, os.path.dirname(script))
runpy.run_path(script, run_name="__main__")
"""


def test_every_updates(steps: int, fraction: float) -> int:
    return max(1, int((steps // STEPS_PER_ROLLOUT) * fraction))


def run_authors(script: Path, smax_map: str, args, workdir: Path, k: int) -> dict:
    """Seed args.seed + k in its own process (NUM_SEEDS=1): with NUM_SEEDS > 1 their script's
    vmapped init runs flax's orthogonal initializer as a batched LAPACK QR, which on this
    2-core machine sat at 0% CPU in its first jitted call (50 min, killed) as ours did before
    decadqn_core/networks/init.py. Their SEED=k is our train.seed=k: both seed a PRNGKey."""
    every = test_every_updates(args.steps, args.test_fraction)
    log = workdir / f"authors_metrics{k}.jsonl"
    log.unlink(missing_ok=True)
    cmd = [sys.executable, "-c", RECORDER, str(script), "+alg=ql_rnn_smax", f"alg.MAP_NAME={smax_map}",
           f"alg.HIDDEN_SIZE={args.hidden}", f"alg.TOTAL_TIMESTEPS={args.steps}",
           f"alg.TEST_INTERVAL={args.test_fraction}", "alg.TEST_DURING_TRAINING=True", "NUM_SEEDS=1",
           f"SEED={args.seed + k}", "WANDB_MODE=offline", "WANDB_LOG_ALL_SEEDS=True", "SAVE_PATH=null",
           f"hydra.run.dir={workdir / f'hydra{k}'}"]
    env = dict(os.environ, JAX_PLATFORMS="cpu", VS_AUTHORS_LOG=str(log), WANDB_SILENT="true")
    wall = _run(cmd, script.parent, env, workdir / f"authors{k}.log")
    s = {"seed": args.seed + k, "env_steps": [], "test_win_rate": [], "test_return": []}
    for line in log.read_text().splitlines():
        row = json.loads(line)
        # Their callback also writes every key under rng<first word of the seed's key>/.
        if row.get("update_steps") is None or int(row["update_steps"]) % every != 0:
            continue
        if "test_returned_won_episode" not in row:
            continue
        s["env_steps"].append(int(row["env_step"]))
        s["test_win_rate"].append(row["test_returned_won_episode"])
        s["test_return"].append(row["test_returned_episode_returns"])
    return {"wall_s": wall, "seeds": [s]}


def run_ours(side: str, smax_map: str, args, workdir: Path, k: int, n: int) -> dict:
    """Seeds args.seed + k .. + k + n - 1, vmapped in one process."""
    interval = test_every_updates(args.steps, args.test_fraction) * STEPS_PER_ROLLOUT
    run_dir = workdir / "runs"
    sets = [*THEIR_SETTINGS, f"network.hidden={args.hidden}", f"train.total_timesteps={args.steps}",
            f"train.num_seeds={n}", f"train.seed={args.seed + k}", f"train.test_interval={interval}",
            # Tests run at chunk starts: chunks of the test interval put them at its multiples,
            # the env steps the authors' tests are at (a chunk of the default log_interval did not).
            f"train.log_interval={interval}",
            f"run.run_dir={run_dir}", f"run.name={side}", *SIDES[side]]
    cmd = [sys.executable, "-m", "services.cli", "train", "--mode", "fused", "--config", f"smax/{smax_map}"]
    for s in sets:
        cmd += ["--set", s]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    wall = _run(cmd, REPO, env, workdir / f"{side}.log")
    seeds = []
    for i, d in enumerate(sorted(run_dir.iterdir())):
        rows = [json.loads(line) for line in (d / "curves.jsonl").read_text().splitlines()]
        tests = [r for r in rows if r.get("kind") == "test" and r["env_steps"] > 0]
        # Our env scales SMAX's reward (env.reward_scale, x10 here); their test env does not.
        scale = yaml.safe_load((d / "config.yaml").read_text())["env"]["reward_scale"]
        seeds.append({"seed": args.seed + k + i, "env_steps": [r["env_steps"] for r in tests],
                      "test_win_rate": [r.get("test_win_rate") for r in tests],
                      "test_return": [r["test_return"] / scale for r in tests]})
    return {"wall_s": wall, "seeds": seeds}


def _run(cmd: list, cwd: Path, env: dict, log: Path) -> float:
    t0 = time.perf_counter()
    with open(log, "w") as f:
        rc = subprocess.run(cmd, cwd=cwd, env=env, stdout=f, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        tail = "\n".join(log.read_text().splitlines()[-25:])
        raise SystemExit(f"{cmd[0]} ... {cmd[-1]} exited {rc}; {log}:\n{tail}")
    return time.perf_counter() - t0


def at_common_steps(results: dict, smax_map: str, sides: list[str], metric: str) -> tuple[list[int], dict]:
    """The test env steps every seed of every side has, within one rollout, and each side's
    [seeds x steps] scores there."""
    def nearest(seed, step):
        i = min(range(len(seed["env_steps"])), key=lambda j: abs(seed["env_steps"][j] - step))
        return seed[metric][i] if abs(seed["env_steps"][i] - step) <= STEPS_PER_ROLLOUT else None

    present = [s for s in sides if f"{s}:{smax_map}" in results]
    if not present:
        return [], {}
    ref = results[f"{present[0]}:{smax_map}"]["seeds"][0]["env_steps"]
    table = {s: [[nearest(seed, x) for x in ref] for seed in results[f"{s}:{smax_map}"]["seeds"]] for s in present}
    keep = [i for i in range(len(ref)) if all(row[i] is not None for rows in table.values() for row in rows)]
    return [ref[i] for i in keep], {s: [[row[i] for i in keep] for row in rows] for s, rows in table.items()}


def report(results: dict, args, command: str) -> str:
    import numpy as np

    from services.observe.robust_stats import per_task_iqm

    lines = ["# Our Dec-ADQN beside the authors' script (SMAX, greedy tests at equal env steps)", "",
             f"Made by `{command}` on this repository's CPU machine (JAX_PLATFORMS=cpu); the claim and "
             "what refutes it: the script's docstring.", "",
             f"Hidden {args.hidden}, {args.seeds} seeds from {args.seed} each side "
             f"({'one a process' if args.per_seed else 'theirs one a process, ours vmapped'}), their settings "
             "(ql_rnn_smax.yaml), 512 greedy test episodes each side at the same env steps.", ""]
    plots = []
    for smax_map in args.maps:
        steps, wins = at_common_steps(results, smax_map, args.sides, "test_win_rate")
        _, rets = at_common_steps(results, smax_map, args.sides, "test_return")
        if not steps:
            continue
        theirs = results.get(f"authors:{smax_map}", {"seeds": []})["seeds"]
        when = (f"theirs at {theirs[0]['env_steps'][-1]:,} env steps for {args.steps:,}: their tests fall on "
                "multiples of the test interval in updates" if theirs else "the authors' side not run yet")
        lines += [f"## {smax_map}", "", f"Each side's last test ({when}).", "",
                  "| side | wall | final win rate IQM [95% CI] | final return IQM [95% CI] | "
                  "per seed (win) |", "|---|---|---|---|---|"]
        present = [x for x in args.sides if f"{x}:{smax_map}" in results]
        final_w = {s: np.asarray([seed["test_win_rate"][-1] for seed in results[f"{s}:{smax_map}"]["seeds"]], float)
                   for s in present}
        final_r = {s: np.asarray([seed["test_return"][-1] for seed in results[f"{s}:{smax_map}"]["seeds"]], float)
                   for s in present}
        iw, ir = per_task_iqm(final_w, 2000, 0), per_task_iqm(final_r, 2000, 1)
        for s in present:
            lines.append(f"| {s} | {results[f'{s}:{smax_map}']['wall_s'] / 60:.0f} min | {iw[s]['value']:.2f} "
                         f"[{iw[s]['ci'][0]:.2f}, {iw[s]['ci'][1]:.2f}] | {ir[s]['value']:.2f} "
                         f"[{ir[s]['ci'][0]:.2f}, {ir[s]['ci'][1]:.2f}] | "
                         f"{', '.join(f'{x:.2f}' for x in final_w[s])} |")
        # Each side against the authors at the last test step the two share (a side whose
        # tests fell elsewhere, e.g. an older run's chunk boundaries, would drag every pair
        # back to the few steps all sides share).
        for s in [x for x in args.sides if x != "authors" and f"{x}:{smax_map}" in results]:
            if f"authors:{smax_map}" not in results:
                break
            pair_steps, pair = at_common_steps(results, smax_map, ["authors", s], "test_win_rate")
            if not pair_steps:
                continue
            last = {k: np.asarray([row[-1] for row in v], float) for k, v in pair.items()}
            iq = per_task_iqm(last, 2000, 2)
            lo, hi = iq["authors"]["ci"]
            inside = lo <= iq[s]["value"] <= hi
            lines.append(f"\n{s} at {pair_steps[-1]} env steps (the last test step it shares with the authors): "
                         f"win-rate IQM {iq[s]['value']:.2f} [{iq[s]['ci'][0]:.2f}, {iq[s]['ci'][1]:.2f}] is "
                         f"{'within' if inside else 'outside'} the authors' {iq['authors']['value']:.2f} "
                         f"[{lo:.2f}, {hi:.2f}].")
        lines.append("")
        plots.append((smax_map, steps, wins, rets))
    if plots:
        lines += [f"![curves]({_plot(plots, args.out)})", ""]
    missing = [f"{s}:{m}" + (f" ({len(results[f'{s}:{m}']['seeds'])} of {args.seeds} seeds)"
                             if f"{s}:{m}" in results else "")
               for m in args.maps for s in args.sides
               if len(results.get(f"{s}:{m}", {"seeds": []})["seeds"]) < args.seeds]
    if missing:
        lines += [f"Not run yet: {', '.join(missing)} (rerun the same command: finished runs are kept).", ""]
    return "\n".join(lines)


def _plot(plots, out: Path) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, len(plots), figsize=(5 * len(plots), 6.5), squeeze=False)
    for j, (smax_map, steps, wins, rets) in enumerate(plots):
        for i, (name, data) in enumerate((("greedy win rate", wins), ("greedy return", rets))):
            ax = axes[i][j]
            for side, rows in data.items():
                a = np.asarray(rows, float)
                ax.plot(steps, a.mean(0), label=side)
                ax.fill_between(steps, a.min(0), a.max(0), alpha=0.2)
            ax.set_title(f"SMAX {smax_map}: {name}")
            ax.set_xlabel("env steps")
            ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=90)
    return "curves.png"


def units(args) -> list[tuple[str, int, int]]:
    """(side, first seed offset, seeds) of each process, in the order they run. The unit of
    work is one process: a seed of theirs, and ours' seeds vmapped; with --per-seed one seed of
    ours too, the sides taking turns seed by seed, so that a run cut short still holds matched
    seeds. Each finished unit is stored at once."""
    if args.per_seed:
        return [(side, k, 1) for k in range(args.seeds) for side in args.sides]
    return [(side, k, 1) if side == "authors" else (side, 0, args.seeds)
            for side in args.sides for k in (range(args.seeds) if side == "authors" else (0,))]


def stored_seeds(entry: dict) -> list[int]:
    """The seed numbers an entry holds; an entry stored before seeds were numbered holds
    seeds 0, 1, ... in order (those runs started at --seed 0)."""
    return [s.get("seed", i) for i, s in enumerate(entry["seeds"])]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--authors", type=Path, required=True, help="adqn_rnn322.py or the folder that holds it")
    ap.add_argument("--maps", nargs="+", default=["3m", "2s3z"])
    ap.add_argument("--sides", nargs="+", default=["authors", "ours", "authors_code"],
                    choices=["authors", *SIDES])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--test-fraction", type=float, default=0.05, help="their TEST_INTERVAL (fraction of updates)")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "vs_authors")
    ap.add_argument("--per-seed", action="store_true",
                    help="one seed per process on our side too, the sides taking turns seed by seed")
    args = ap.parse_args(argv)
    script = (args.authors / "adqn_rnn322.py" if args.authors.is_dir() else args.authors).resolve()
    if not script.exists():
        raise SystemExit(f"--authors: {script} not found (the authors' adqn_rnn322.py or its folder)")
    args.out.mkdir(parents=True, exist_ok=True)
    store = args.out / "results.json"
    results = json.loads(store.read_text()) if store.exists() else {}
    command = "python benchmarks/vs_authors.py " + " ".join(argv if argv is not None else sys.argv[1:])
    for smax_map in args.maps:
        for side, k, n in units(args):
            key = f"{side}:{smax_map}"
            entry = results.get(key)
            if entry is not None and (entry["steps"], entry["hidden"]) != (args.steps, args.hidden):
                raise SystemExit(f"{store}: {key} was run with --steps {entry['steps']} --hidden {entry['hidden']}; "
                                 "give another --out for other settings")
            if entry is not None and set(range(args.seed + k, args.seed + k + n)) <= set(stored_seeds(entry)):
                print(f"{key} seed {args.seed + k}: kept from {store}")
                continue
            work = Path(tempfile.mkdtemp(prefix=f"vs_authors_{side}_{smax_map}_"))
            print(f"{key} seed {args.seed + k}{f'-{args.seed + k + n - 1}' if n > 1 else ''}: running ({work})",
                  flush=True)
            out = (run_authors(script, smax_map, args, work, k) if side == "authors"
                   else run_ours(side, smax_map, args, work, k, n))
            entry = entry or {"wall_s": 0.0, "seeds": [], "steps": args.steps, "seeds_n": args.seeds,
                              "hidden": args.hidden}
            entry["wall_s"] += out["wall_s"]
            entry["seeds"] += out["seeds"]
            results[key] = entry
            store.write_text(json.dumps(results, indent=1))
            print(f"{key}: seed done in {out['wall_s']:.0f} s", flush=True)
            (args.out / "README.md").write_text(report(results, args, command))
    text = report(results, args, command)
    (args.out / "README.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
