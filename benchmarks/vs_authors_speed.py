"""Env steps per second of our Dec-ADQN beside the authors' script, side by side (issue 31).

    .venv/bin/python benchmarks/vs_authors_speed.py --authors PATH [--map 3m] [--reps 1] \
        [--sides authors ours ours_per_step] [--out docs/results/vs_authors/speed.json]

Whole-process wall times of training runs of two lengths, 5e4 and 1.5e5 env steps, at the
authors' settings (ql_rnn_smax.yaml: 12 envs x 128 steps, buffer 4992, first update after 32
rollouts, 8 epochs; hidden 64, one seed, no tests during training), and the marginal rate
between them, 1e5 / (t(1.5e5) - t(5e4)): what a longer run adds per env step, without the
start (imports, compiles) both lengths pay alike. The authors' `adqn_rnn322.py` runs
unchanged in a subprocess, as in vs_authors.py. Every (rep, side, length) runs in turn, the
sides interleaved within a rep, so that a machine's drift slows each side alike; each rate's
ratio is to the authors' in the same rep (odd reps run the sides in reverse order).

Sides: `authors`; `ours`, `decadqn train --mode fused` with the SMAX paper preset
(algo.authors_code: their update) and this repository's defaults otherwise; `ours_per_step`,
the same with network.gru_products=per_step (the GRU gradient as autodiff of the loop, what
ours was before the hoisted gradient).
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import statistics
import sys
import tempfile

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

from vs_authors import RECORDER, THEIR_SETTINGS, _run  # noqa: E402

LENGTHS = (50_000, 150_000)
SIDES = {"ours": [], "ours_per_step": ["network.gru_products=per_step"]}


def authors_cmd(script: Path, smax_map: str, hidden: int, steps: int, work: Path) -> tuple[list, Path, dict]:
    cmd = [sys.executable, "-c", RECORDER, str(script), "+alg=ql_rnn_smax", f"alg.MAP_NAME={smax_map}",
           f"alg.HIDDEN_SIZE={hidden}", f"alg.TOTAL_TIMESTEPS={steps}", "alg.TEST_DURING_TRAINING=False",
           "NUM_SEEDS=1", "SEED=0", "WANDB_MODE=offline", "SAVE_PATH=null", f"hydra.run.dir={work / 'hydra'}"]
    env = dict(os.environ, JAX_PLATFORMS="cpu", VS_AUTHORS_LOG=str(work / "metrics.jsonl"), WANDB_SILENT="true")
    return cmd, script.parent, env


def ours_cmd(side: str, smax_map: str, hidden: int, steps: int, work: Path) -> tuple[list, Path, dict]:
    sets = [*THEIR_SETTINGS, f"network.hidden={hidden}", f"train.total_timesteps={steps}", "train.test_interval=0",
            f"run.run_dir={work / 'runs'}", f"run.name={side}", *SIDES[side]]
    cmd = [sys.executable, "-m", "services.cli", "train", "--mode", "fused", "--config", f"smax/{smax_map}"]
    for s in sets:
        cmd += ["--set", s]
    return cmd, REPO, dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--authors", type=Path, required=True, help="adqn_rnn322.py or the folder that holds it")
    ap.add_argument("--map", default="3m")
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--reps", type=int, default=1)
    ap.add_argument("--sides", nargs="+", default=["authors", "ours", "ours_per_step"], choices=["authors", *SIDES])
    ap.add_argument("--out", type=Path, default=None, help="JSON of every wall time and the table")
    args = ap.parse_args(argv)
    script = (args.authors / "adqn_rnn322.py" if args.authors.is_dir() else args.authors).resolve()
    if not script.exists():
        raise SystemExit(f"--authors: {script} not found (the authors' adqn_rnn322.py or its folder)")
    walls: dict[str, list[dict]] = {s: [] for s in args.sides}
    for rep in range(args.reps):
        # Odd reps run the sides in reverse (ABBA), so that a drift of the machine's speed
        # within a sitting favours no side.
        for side in (args.sides if rep % 2 == 0 else args.sides[::-1]):
            row = {}
            for steps in LENGTHS:
                work = Path(tempfile.mkdtemp(prefix=f"vs_authors_speed_{side}_{steps}_"))
                cmd, cwd, env = (authors_cmd(script, args.map, args.hidden, steps, work) if side == "authors"
                                 else ours_cmd(side, args.map, args.hidden, steps, work))
                row[steps] = _run(cmd, cwd, env, work / "run.log")
                print(f"rep {rep} {side} {steps}: {row[steps]:.1f} s", flush=True)
            walls[side].append(row)
    lo, hi = LENGTHS
    marginal = {s: [(hi - lo) / (r[hi] - r[lo]) for r in rows] for s, rows in walls.items()}
    lines = [f"SMAX {args.map}, hidden {args.hidden}, the authors' settings, one seed, no tests; whole-process "
             f"wall times, {args.reps} rep(s), medians; marginal = 1e5 / (t(1.5e5) - t(5e4)).", "",
             "| side | 5e4 | 1.5e5 | marginal env steps/s | vs authors (per rep) |", "|---|---|---|---|---|"]
    for s, rows in walls.items():
        ratio = ("" if "authors" not in marginal or s == "authors" else
                 ", ".join(f"{m / a:.2f}x" for m, a in zip(marginal[s], marginal["authors"])))
        lines.append(f"| {s} | {statistics.median(r[lo] for r in rows):.1f} s | "
                     f"{statistics.median(r[hi] for r in rows):.1f} s | {statistics.median(marginal[s]):.0f} | "
                     f"{ratio} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"command": "python benchmarks/vs_authors_speed.py " +
                                        " ".join(argv if argv is not None else sys.argv[1:]),
                                        "walls": {s: [{str(k): v for k, v in r.items()} for r in rows]
                                                  for s, rows in walls.items()},
                                        "table": text}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
