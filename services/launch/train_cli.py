"""`decadqn train`: load and validate a config, then run it in the chosen mode.

    decadqn train --mode fused|local|cluster --config PRESET_OR_YAML [--set KEY=VALUE ...]
    decadqn train --resume RUN_DIR [--set KEY=VALUE ...]

Everything that can be checked before training is checked first (config, services
section, environment, a given replay address and token, the Ray cluster), and fails
with exit status 2 and a message that names the culprit.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import sys

from decadqn_core import config as C
from decadqn_core import presets

MODES = ("fused", "local", "cluster")


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="decadqn train")
    ap.add_argument("--mode", default=None, help=f"one of {list(MODES)} (default fused; on --resume, the run's)")
    ap.add_argument("--config", help="a YAML path or a preset name (e.g. smoke/overcooked_v2_cramped_room)")
    ap.add_argument("--resume", metavar="RUN_DIR", help="continue a stopped run (fused: one stopped by Ctrl-C or "
                    "SIGTERM; local/cluster: also one that crashed)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config value, e.g. --set train.lr=1e-3 (repeatable)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--hold-at-env-steps", type=_env_steps, default=None, metavar="N",
                    help="local/cluster: let the actors take no env steps past N, then keep the run in flight "
                         "(learner, tests, services and metrics go on) until Ctrl-C, which checkpoints it for "
                         "--resume; for tests, dashboard demos and debugging. Not kept in the run's config")
    return ap.parse_args(argv)


def _env_steps(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of env steps, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number of env steps >= 0, got {value}")
    return value


def _fail(message: str) -> int:
    print(f"decadqn train: {message}", file=sys.stderr)
    return 2


def main(argv: list[str]) -> int:
    args = parse(argv)
    if args.mode is not None and args.mode not in MODES:
        return _fail(f"--mode: unknown mode {args.mode!r}; valid choices: {list(MODES)}")
    if bool(args.config) == bool(args.resume):
        return _fail("give exactly one of --config (a new run) or --resume RUN_DIR")
    try:
        if args.resume:
            from services.launch.driver import read_run_file

            run_dir = Path(args.resume)
            if not (run_dir / "config.yaml").exists():
                return _fail(f"--resume {run_dir}: no config.yaml there; not a run directory")
            try:
                mode = args.mode or read_run_file(run_dir)["mode"]
            except C.ConfigError:
                from services.launch.fused_run import GROUP_FILE

                if not ((run_dir / "checkpoints" / "fused").is_dir() or (run_dir / GROUP_FILE).exists()):
                    raise
                mode = "fused"  # a stopped fused run (or a seed of a vmapped one): no distributed run file
            cfg = C.load(run_dir / "config.yaml", args.overrides)
        else:
            run_dir = None
            mode = args.mode or "fused"
            cfg = C.load(presets.resolve(args.config), args.overrides)
        if args.no_progress:
            cfg = C.replace(cfg, run={"progress_bar": False})
        if mode != "fused" and cfg.train.num_seeds > 1:
            raise C.ConfigError(f"train.num_seeds: {cfg.train.num_seeds} vmapped seeds run in one fused program; "
                                f"--mode {mode} trains one seed per run (use a sweep's seeds for several)")
        if mode != "fused":
            from services import run_config

            run_config.parse(cfg)
        # Environment and algorithm errors surface here, before anything is compiled.
        from decadqn_core.envs import make_env
        make_env(cfg.env)
        from decadqn_core.loggers import check_available
        check_available(cfg.logging)
    except C.ConfigError as exc:
        return _fail(str(exc))
    if mode == "fused":
        if args.hold_at_env_steps is not None:
            return _fail("--hold-at-env-steps holds the actors of a local or cluster run; fused mode has none")
        from services.launch.fused_run import run_fused

        return run_fused(cfg, run_dir, args.overrides)
    return run_distributed(cfg, mode, run_dir, args.hold_at_env_steps)


def run_distributed(cfg: C.Config, mode: str, run_dir: Path | None, hold_at_env_steps: int | None = None) -> int:
    from decadqn_core.curves import RunDir
    from services.launch.driver import RoleFailed
    from services.launch.preflight import PreflightError

    try:
        from services.launch.run_local import preflight

        preflight(cfg)
        if mode == "cluster":
            from services.launch.run_cluster import connect, service_hosts

            connect()
            from services import run_config as RC
            from services.launch.preflight import check_exposure

            sc = RC.parse(cfg)
            check_exposure(sc, service_hosts(sc))
    except (PreflightError, C.ConfigError) as exc:
        return _fail(str(exc))
    if run_dir is None:
        run = RunDir.create(cfg, mode)
    else:
        run = RunDir(run_dir)
        run.write_config(cfg)
    print(f"run directory: {run.path}", flush=True)
    try:
        if mode == "local":
            from services.launch import run_local

            s = run_local.run(cfg, run, hold_at_env_steps=hold_at_env_steps)
        else:
            from services.launch import run_cluster

            s = run_cluster.run(cfg, run, hold_at_env_steps=hold_at_env_steps)
    except (PreflightError, C.ConfigError) as exc:
        return _fail(str(exc))
    except RoleFailed as exc:
        print(f"decadqn train: a role failed; see {run.path / 'logs'}\n{exc}", file=sys.stderr)
        return 1
    how = "interrupted" if s["interrupted"] else ("done" if s["completed"] else "stopped")
    sps = s["env_steps_per_s"] or 0.0
    print(f"{how}: {s['env_steps']} env steps, {s['grad_steps']} gradient steps in {s['wall_s']:.0f} s "
          f"({sps:.0f} env steps/s)")
    from services.observe.run_plot import finish

    for line in finish(run.path, s, cfg.env.name == "smax"):
        print(line)
    print(f"curve: {run.curves}")
    print(f"summary: {run.path / 'summary.json'}")
    if s["interrupted"] or not s["completed"]:
        # A cluster run resumes as it started, as a Ray job (a plain `decadqn train --resume`
        # on a client machine has no cluster to run on: "no Ray cluster at ...").
        again = f"decadqn train --resume {run.path}"
        if mode == "cluster":
            again = f"ray job submit --runtime-env deploy/ray/runtime_env.yaml -- {again}"
        print(f"resume with: {again}")
    return 130 if s["interrupted"] else 0
