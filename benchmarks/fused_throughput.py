"""Env steps/s and updates/s of the fused trainer, several algorithms side by side.

    .venv/bin/python benchmarks/fused_throughput.py --config smax/3m --set network.hidden=64 \
        --algos dec_adqn vdn --iterations 20

Compilation is excluded: each algorithm first runs `--warmup` iterations (with learning on),
then `--iterations` timed ones. Algorithms alternate over `--repeats` rounds so that the
machine's drift hits all of them alike; the table reports the median round.

`--seeds 1 2 4 8` measures each algorithm at each number of vmapped seeds (train.num_seeds)
instead: env steps/s per seed and in all, side by side.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time

import jax

from decadqn_core import config as C
from decadqn_core import presets
from decadqn_core.fused import FusedTrainer, first_seed


def measure(trainer: FusedTrainer, state, iterations: int):
    chunk = trainer.make_chunk(1)
    first = first_seed
    g0, s0 = first(state.train.grad_steps), first(state.env_step)
    t0 = time.perf_counter()
    for _ in range(iterations):
        state, _ = chunk(state)
    jax.block_until_ready(state.train.params)
    dt = time.perf_counter() - t0
    return state, (first(state.env_step) - s0) / dt, (first(state.train.grad_steps) - g0) / dt


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="smoke/overcooked_v2_cramped_room")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--algos", nargs="+", default=["dec_adqn", "vdn"])
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seeds", type=int, nargs="+", help="vmapped seeds (train.num_seeds) to compare")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    runs = {}
    variants = [(a, k) for a in args.algos for k in (args.seeds or [1])]
    for algo, seeds in variants:
        # learning_starts=0 and a buffer pre-filled by the warm-up: every timed iteration updates.
        cfg = C.load(presets.resolve(args.config), [*args.overrides, f"algo.name={algo}", "train.learning_starts=0",
                                                    f"train.num_seeds={seeds}"])
        trainer = FusedTrainer(cfg)
        state = trainer.init()
        warm = max(args.warmup, -(-cfg.train.batch_size // cfg.train.num_envs) + 1)
        t0 = time.perf_counter()
        state, _, _ = measure(trainer, state, warm)
        name = algo if not args.seeds else f"{algo} x{seeds} seeds"
        runs[name] = {"trainer": trainer, "state": state, "cfg": cfg, "compile_s": time.perf_counter() - t0,
                      "sps": [], "ups": [], "seeds": seeds}
    for _ in range(args.repeats):
        for r in runs.values():
            r["state"], sps, ups = measure(r["trainer"], r["state"], args.iterations)
            r["sps"].append(sps)
            r["ups"].append(ups)

    rows = []
    for algo, r in runs.items():
        t = r["cfg"].train
        rows.append({
            "algo": algo, "seeds": r["seeds"], "env_steps_per_s": statistics.median(r["sps"]),
            "updates_per_s": statistics.median(r["ups"]),
            "rounds_env_steps_per_s": [round(x) for x in r["sps"]], "warmup_incl_compile_s": round(r["compile_s"], 1),
            "settings": f"{t.num_envs} envs x {t.num_steps} steps, {t.num_epochs} epochs x batch {t.batch_size}, "
                        f"hidden {r['cfg'].network.hidden}",
        })
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"backend {jax.default_backend()} ({jax.devices()[0].device_kind}), python {platform.python_version()}, "
          f"jax {jax.__version__}; config {args.config} {' '.join(args.overrides)}")
    print("| algorithm | env steps/s (per seed) | updates/s | rounds (env steps/s) | all seeds' env steps/s "
          "| warm-up incl. compile | settings |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['algo']} | {r['env_steps_per_s']:.0f} | {r['updates_per_s']:.1f} | {r['rounds_env_steps_per_s']} "
              f"| {r['env_steps_per_s'] * r['seeds']:.0f} | {r['warmup_incl_compile_s']} s | {r['settings']} |")
    if len(rows) > 1:
        base = rows[0]
        for r in rows[1:]:
            print(f"ratio {r['algo']}/{base['algo']} env steps/s: {r['env_steps_per_s'] / base['env_steps_per_s']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
