"""`decadqn eval RUN_DIR`: the greedy policy a run saved, on N seeded test episodes.

Reads the run's config.yaml and its newest learner checkpoint (`checkpoints/learner/`, the
one format every mode writes), plays N greedy test episodes with the run's own test
protocol, and prints the return and win rate with 95% intervals beside the uniformly random
policy's on the same episodes (same key). Loads without Ray or the services.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import sys


def _interval(mean: float, std: float, n: int) -> list[float]:
    half = 1.96 * std / math.sqrt(max(n, 1))
    return [mean - half, mean + half]


def _win_interval(p: float, n: int) -> list[float]:
    """Wilson's 95% interval of a proportion (sane at p = 0 or 1, unlike the normal one)."""
    z = 1.96
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [max(0.0, centre - half), min(1.0, centre + half)]


def load_saved(run_dir: str | Path, episodes: int | None = None):
    """(config, a one-seed FusedTrainer for its env and networks, the saved TrainState, the
    checkpoint's counters and path) of a run directory."""
    import jax

    from decadqn_core import config as C
    from decadqn_core.fused import FusedTrainer
    from services.roles import checkpoint as ckpt

    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.yaml"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{run_dir}: no config.yaml (give a run directory `decadqn train` made)")
    cfg = C.load(cfg_path)
    cfg = C.replace(cfg, train={"num_seeds": 1, "test_episodes": episodes or cfg.train.test_episodes,
                                "test_eps": 0.0, "watchdog_s": 0})
    trainer = FusedTrainer(cfg)
    template = trainer.learner.init(jax.random.PRNGKey(0))
    found = ckpt.load_latest(run_dir / "checkpoints" / "learner", template)
    if found is None:
        raise FileNotFoundError(f"{run_dir}: no saved parameters in checkpoints/learner/ (a run made before "
                                "fused runs saved theirs, or one stopped before its first checkpoint)")
    train, _, counters, _, path = found
    return cfg, trainer, train, {**counters, "path": path}


def evaluate_run(run_dir: str | Path, episodes: int | None = None, seed: int = 0) -> dict:
    import jax

    cfg, trainer, train, counters = load_saved(run_dir, episodes)
    n, path = cfg.train.test_episodes, counters["path"]
    key = jax.random.PRNGKey(seed)
    greedy = {k: float(v) for k, v in jax.device_get(trainer.evaluate(train.params["agent"], key)).items()}
    rand = {k: float(v) for k, v in jax.device_get(trainer.evaluate_random(train.params["agent"], key)).items()}
    out = {"run": str(run_dir), "checkpoint": str(path), "env_steps": counters.get("env_steps"),
           "grad_steps": counters.get("grad_steps"), "episodes": n, "seed": seed}
    for name, r in (("greedy", greedy), ("random", rand)):
        out[name] = {"return": r["test_return"], "return_std": r["test_return_std"],
                     "return_ci95": _interval(r["test_return"], r["test_return_std"], n)}
        if cfg.env.name == "smax":
            out[name].update(win_rate=r["test_win_rate"], win_rate_ci95=_win_interval(r["test_win_rate"], n))
        if cfg.env.name in ("overcooked_v2", "overcooked"):
            out[name]["shaped_return"] = r["test_shaped_return"]
    if cfg.env.name == "dpomdp":
        out["exact"] = exact_of(cfg, trainer, train)
    return out


def exact_of(cfg, trainer, train) -> dict:
    """A dpomdp run's greedy policy, exactly: its value J(π) and its PBP certificate (each
    agent's exact best-response gain), beside the best value DAPI finds from 20 starts."""
    from decadqn_core.envs.dpomdp import load_model
    from decadqn_core.envs.dpomdp_eval import neural_policy
    from decadqn_core.tabular.dapi import certify, run_restarts

    model = load_model(cfg.env.problem)
    horizon = cfg.env.horizon
    policy = neural_policy(trainer.agent, train.params["agent"], model, horizon)
    cert = certify(model, policy)
    best = max(run_restarts(model, horizon, 20, seed=0).values)
    return {"problem": cfg.env.problem, "horizon": horizon, "value": cert.value, "pbp": cert.certified,
            "best_response_gains": list(cert.gaps), "dapi_best_of_20": best}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="decadqn eval", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--episodes", type=int, default=None, help="test episodes (default: the run's test_episodes)")
    ap.add_argument("--seed", type=int, default=0, help="the episodes' key: the same seed, the same episodes")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout, nothing else")
    args = ap.parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        print("decadqn eval: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        out = evaluate_run(args.run_dir, args.episodes, args.seed)
    except (FileNotFoundError, ValueError) as exc:
        print(f"decadqn eval: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(out))
        return 0
    steps = "" if out["env_steps"] is None else f"{out['env_steps']} env steps, "  # a learner's counts no env steps
    print(f"{out['run']}: {out['checkpoint']} ({steps}{out['grad_steps']} gradient steps)")
    for name in ("greedy", "random"):
        r = out[name]
        line = (f"  {name:6s} return {r['return']:.3f} [95% CI {r['return_ci95'][0]:.3f}, {r['return_ci95'][1]:.3f}]")
        if "win_rate" in r:
            line += f"  win rate {r['win_rate']:.3f} [{r['win_rate_ci95'][0]:.3f}, {r['win_rate_ci95'][1]:.3f}]"
        print(line)
    print(f"  ({out['episodes']} episodes, seed {out['seed']})")
    if "exact" in out:
        x = out["exact"]
        gains = [round(g, 4) for g in x["best_response_gains"]]
        print(f"  exact: J = {x['value']:.4f} on {x['problem']} h{x['horizon']}, "
              f"{'PBP' if x['pbp'] else 'not PBP'} (best-response gains {gains}); "
              f"DAPI's best of 20 starts {x['dapi_best_of_20']:.4f}")
    return 0
