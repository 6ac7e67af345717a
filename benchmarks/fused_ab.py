"""Side-by-side timing of the fused trainer's learning iterations under config variants (issue 31).

    .venv/bin/python benchmarks/fused_ab.py --algo dec_adqn --variants network.gru_products=per_step \
        network.gru_products=auto [--chunk 2] [--reps 7]

Each variant is one FusedTrainer at the authors' SMAX settings (roofline.THEIR_SETTINGS, with
learning from the third rollout on, the first whose buffer holds a batch), its chunk program of --chunk
iterations (a rollout and 8 gradient steps each, as the run's own loop calls it: one jitted
scan, or the host-driven loop under train.loop=host) compiled and warmed up; the timed chunks
are interleaved round-robin, so that a noisy machine slows every variant alike. Prints env
steps/s per variant and the ratio to the first. What a training run adds per env step once
it learns, without the start-up; a variant is a comma-joined list of KEY=VALUE overrides.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import statistics
import sys
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from roofline import their_config  # noqa: E402


def build(algo: str, smax_map: str, hidden: int, overrides: list[str], chunk: int):
    import jax

    from decadqn_core.fused import FusedTrainer

    cfg = their_config(algo, smax_map, hidden,
                       ["train.learning_starts=1536", "train.total_timesteps=10000000", *overrides])
    trainer = FusedTrainer(cfg)
    state = trainer.init()
    run = trainer.make_chunk(chunk)
    holder = {"state": state}

    def call():
        holder["state"], metrics = run(holder["state"])
        jax.block_until_ready(metrics)
        return metrics

    # Compiles, then fills the buffer with a batch (32 sequences: 3 rollouts) and learns.
    for _ in range(4):
        if float(jax.numpy.min(call()["learned"])) == 1.0:
            break
    else:
        raise AssertionError("the timed chunks must learn in every iteration")
    return call, trainer.steps_per_iteration * chunk


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algo", default="dec_adqn")
    ap.add_argument("--map", default="3m")
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=2)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--variants", nargs="+", required=True)
    args = ap.parse_args(argv)
    built = [build(args.algo, args.map, args.hidden, [o for o in v.split(",") if o and o != "default"], args.chunk)
             for v in args.variants]
    times = [[] for _ in built]
    for _ in range(args.reps):
        for i, (call, _) in enumerate(built):
            t0 = time.perf_counter()
            call()
            times[i].append(time.perf_counter() - t0)
    print(f"{args.algo}, SMAX {args.map}, hidden {args.hidden}, the authors' settings; chunks of {args.chunk} "
          f"learning iterations, median of {args.reps} interleaved")
    print("| variant | s per chunk | env steps/s | speed-up |")
    print("|---|---|---|---|")
    base = statistics.median(times[0])
    for v, (_, steps), t in zip(args.variants, built, times):
        med = statistics.median(t)
        print(f"| {v or 'default'} | {med:.2f} | {steps / med:.0f} | {base / med:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
