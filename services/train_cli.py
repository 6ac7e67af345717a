"""`decadqn train`: load and validate a config, then run it in the chosen mode."""
from __future__ import annotations

import argparse
import sys

from decadqn_core import config as C
from decadqn_core import presets

MODES = ("fused", "local", "cluster")


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="decadqn train")
    ap.add_argument("--mode", default="fused", help=f"one of {list(MODES)}")
    ap.add_argument("--config", required=True, help="a YAML path or a preset name (e.g. smoke/overcooked_v2_cramped_room)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value, e.g. --set train.lr=1e-3 (repeatable)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap.parse_args(argv)


def main(argv: list[str]) -> int:
    args = parse(argv)
    if args.mode not in MODES:
        print(f"decadqn train: --mode: unknown mode {args.mode!r}; valid choices: {list(MODES)}", file=sys.stderr)
        return 2
    try:
        cfg = C.load(presets.resolve(args.config), args.overrides)
        # Environment and algorithm errors surface here, before anything is compiled.
        from decadqn_core.envs import make_env
        make_env(cfg.env)
    except C.ConfigError as exc:
        print(f"decadqn train: {exc}", file=sys.stderr)
        return 2
    if args.no_progress:
        cfg = C.replace(cfg, run={"progress_bar": False})
    if args.mode == "fused":
        return run_fused(cfg)
    print(f"decadqn train: --mode {args.mode} is not available in this version yet; use --mode fused",
          file=sys.stderr)
    return 2


def run_fused(cfg: C.Config) -> int:
    from decadqn_core.curves import RunDir
    from decadqn_core.fused import FusedTrainer

    run = RunDir.create(cfg, "fused")
    print(f"run directory: {run.path}")
    trainer = FusedTrainer(cfg)
    out = trainer.train(run)
    s = out["summary"]
    print(f"done: {s['env_steps']} env steps, {s['grad_steps']} gradient steps in {s['wall_s']:.0f} s "
          f"({s['env_steps_per_s']:.0f} env steps/s); final greedy test return {s['final_test_return']}")
    print(f"curve: {run.curves}")
    print(f"summary: {run.path / 'summary.json'}")
    return 0
