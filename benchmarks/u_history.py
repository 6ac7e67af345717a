"""What U's history options change on the smoke presets, side by side in one process.

OvercookedV2 cramped_room: `train.burn_in` (the paper preset's 16, the smoke preset's 8)
against none. SMAX 3m: episode-aligned rollouts (`train.reset_every_rollout`, the SMAX
presets' default) against rollouts that continue across updates. Each pair runs with the same
seed one after the other; the table gives throughput, U's TD loss over the second half of the
run, the training return over the same half, and the last greedy test.

    .venv/bin/python benchmarks/u_history.py [--steps-scale 1.0] [--seeds 0 1] [--only smax] > docs/u_history.md
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from decadqn_core import config as C
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR

PAIRS = [
    ("smoke/overcooked_v2_cramped_room", "burn-in 8 (smoke default)", []),
    ("smoke/overcooked_v2_cramped_room", "no burn-in", ["train.burn_in=0"]),
    ("smoke/smax_3m", "episode-aligned (default)", []),
    ("smoke/smax_3m", "continuing rollouts", ["train.reset_every_rollout=false"]),
]


def run(preset: str, overrides: list[str], scale: float, seed: int) -> dict:
    cfg = C.load(CONFIG_DIR / f"{preset}.yaml", overrides + [f"train.seed={seed}"])
    cfg = C.replace(cfg, train={"total_timesteps": int(cfg.train.total_timesteps * scale)}, run={"progress_bar": False})
    trainer = FusedTrainer(cfg)
    t0 = time.perf_counter()
    out = trainer.train(progress=False)
    wall = time.perf_counter() - t0
    rows = [r for r in out["rows"] if r.get("loss_u") is not None and r["env_steps"] > cfg.train.total_timesteps / 2]
    episodes = sum(r["episodes"] for r in rows)
    per_episode = lambda key: sum(r.get(key, 0.0) * r["episodes"] for r in rows) / max(episodes, 1.0)
    last = out["tests"][-1] if out["tests"] else {}
    return {
        "seq_len": trainer.seq_spec["valid"][0][0], "wall_s": wall, "sps": out["summary"]["env_steps_per_s"],
        "loss_u": float(np.mean([r["loss_u"] for r in rows])) if rows else float("nan"),
        "train_return": per_episode("train_return"), "train_win_rate": per_episode("train_win_rate"),
        "test_return": last.get("test_return", float("nan")), "test_win_rate": last.get("test_win_rate", float("nan")),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps-scale", type=float, default=1.0, help="fraction of each preset's total_timesteps")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="train.seed values; each pair runs per seed")
    ap.add_argument("--only", default="", help="run only the presets whose name contains this")
    args = ap.parse_args()
    seeds = " ".join(map(str, args.seeds))
    only = f" --only {args.only}" if args.only else ""
    command = f".venv/bin/python benchmarks/u_history.py --steps-scale {args.steps_scale} --seeds {seeds}{only}"
    print(f"Command: `{command}`\n")
    print("| preset | option | seed | T | wall s | env steps/s | U TD loss | train return | train win rate | "
          "last greedy return | greedy win rate |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        for preset, name, overrides in PAIRS:
            if args.only in preset:
                row(preset, name, seed, run(preset, overrides, args.steps_scale, seed))
    print("\nU TD loss, train return and train win rate: means over the second half of the run (per update / "
          "per finished episode, exploring); greedy: the last test.")


def row(preset: str, name: str, seed: int, r: dict) -> None:
    print(f"| {preset} | {name} | {seed} | {r['seq_len']} | {r['wall_s']:.0f} | {r['sps']:.0f} | {r['loss_u']:.4f} | "
          f"{r['train_return']:.2f} | {r['train_win_rate']:.2f} | {r['test_return']:.2f} | "
          f"{r['test_win_rate']:.2f} |", flush=True)


if __name__ == "__main__":
    main()
