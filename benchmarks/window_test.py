"""A saved run's greedy policy tested two ways: ours (the first episode of each of E envs,
every episode to its end) and the way the authors' script tests (E auto-resetting envs run
for T steps from a reset; the mean over the episodes that *ended* inside the window).

    .venv/bin/python benchmarks/window_test.py RUN_DIR [RUN_DIR ...] [--envs 512] [--steps 128]

Why: the two protocols weight episodes differently. In the window an env that ends two
short episodes counts twice and one still running at step T counts not at all, so the
window's mean leans toward short episodes; on SMAX, where a fight that is won or lost
quickly ends early and a passive policy runs to the time limit, the two can disagree. The
claim checked: on the same parameters the two win rates agree (within their binomial
95% intervals); a disagreement means a comparison across the protocols is not like for like.
The random policy (eps = 1) is tested the same two ways beside it.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import sys

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _ci(p: float, n: int) -> list[float]:
    half = 1.96 * math.sqrt(max(p * (1 - p), 1e-12) / max(n, 1))
    return [max(0.0, p - half), min(1.0, p + half)]


def window(trainer, params, envs: int, steps: int, eps: float, seed: int) -> dict:
    """The authors' protocol with our rollout: E envs from a reset, T steps, auto-reset."""
    import jax

    from decadqn_core.rollout import init_carry, make_rollout

    k_reset, k_run = jax.random.split(jax.random.PRNGKey(seed))
    carry = init_carry(trainer.env, trainer.agent, k_reset, envs)
    rollout = jax.jit(make_rollout(trainer.env, trainer.agent, trainer.cfg, steps))
    _, _, stats = rollout(params, carry, 0, eps, k_run)
    done = jax.device_get(stats["done"]).astype(bool)
    won = jax.device_get(stats["won"]).astype(bool)
    ret = jax.device_get(stats["return"])
    n = int(done.sum())
    scale = trainer.cfg.env.reward_scale
    p = float(won.sum()) / max(n, 1)
    return {"episodes": n, "win_rate": p, "win_ci": _ci(p, n),
            "return": float((ret * done).sum()) / max(n, 1) / scale,
            "episodes_per_env": n / envs}


def ours(trainer, params, envs: int, eps: float, seed: int) -> dict:
    """Our test protocol (decadqn_core/rollout.py make_evaluate): each env's first episode."""
    import jax

    from decadqn_core.rollout import make_evaluate

    res = jax.device_get(jax.jit(make_evaluate(trainer.env, trainer.agent, envs, eps))(params,
                                                                                      jax.random.PRNGKey(seed)))
    p = float(res["test_win_rate"])
    return {"episodes": envs, "win_rate": p, "win_ci": _ci(p, envs),
            "return": float(res["test_return"]) / trainer.cfg.env.reward_scale}


def main(argv=None) -> int:
    from services.launch.eval_cli import load_saved

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--envs", type=int, default=512)
    ap.add_argument("--steps", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    rows = []
    for run in args.runs:
        cfg, trainer, train, counters = load_saved(run)
        params = train.params["agent"]
        row = {"run": str(run), "env_steps": counters.get("env_steps")}
        for name, eps in (("greedy", 0.0), ("random", 1.0)):
            row[name] = {"ours": ours(trainer, params, args.envs, eps, args.seed),
                         "window": window(trainer, params, args.envs, args.steps, eps, args.seed)}
        rows.append(row)
        g = row["greedy"]
        print(f"{run.name}: greedy win ours {g['ours']['win_rate']:.3f} ({args.envs} episodes), window "
              f"{g['window']['win_rate']:.3f} ({g['window']['episodes']} episodes ended in {args.steps} steps); "
              f"return ours {g['ours']['return']:.3f}, window {g['window']['return']:.3f}", flush=True)
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
