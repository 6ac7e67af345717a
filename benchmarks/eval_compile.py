"""What a run pays to compile its tests: one evaluation program per ε (greedy, ε-greedy,
random; how the fused trainer and the evaluator role built them before) against one program
with ε an argument (decadqn_core.rollout.make_tests), side by side in one process.

    .venv/bin/python benchmarks/eval_compile.py [--config smoke/smax_3m] [--set k=v ...] [--repeats 2]

Each repeat compiles both ways from scratch (the persistent compile cache off, the in-memory
one cleared), the order alternating, and checks that both give the same test results.
Prints compile seconds per way and their ratio."""
from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from decadqn_core import config as C
from decadqn_core.envs import make_env
from decadqn_core.fused import eval_key
from decadqn_core.presets import resolve
from decadqn_core.rollout import make_evaluate, make_tests
from decadqn_core.update import build


def per_eps(env, agent, n, test_eps, params, key) -> tuple[float, dict]:
    started = time.perf_counter()
    results = {}
    for eps in [0.0, 1.0] + ([test_eps] if test_eps > 0 else []):
        results[eps] = jax.device_get(jax.jit(make_evaluate(env, agent, n, eps=eps))(params, key))
    return time.perf_counter() - started, results


def one_program(env, agent, n, test_eps, params, key) -> tuple[float, dict]:
    started = time.perf_counter()
    test, random = make_tests(env, agent, n, test_eps)
    greedy = jax.device_get(test(params, key))
    results = {0.0: {k: v for k, v in greedy.items() if not k.startswith("test_eps_")},
               1.0: jax.device_get(random(params, key))}
    if test_eps > 0:
        results[test_eps] = {"test_" + k[len("test_eps_"):]: v for k, v in greedy.items() if k.startswith("test_eps_")}
    return time.perf_counter() - started, results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="smoke/smax_3m")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    jax.config.update("jax_enable_compilation_cache", False)
    cfg = C.load(resolve(args.config), args.overrides)
    env = make_env(cfg.env)
    learner = build(cfg, env.spec)
    agent = learner.model.agent
    params = learner.init(jax.random.PRNGKey(0)).params["agent"]
    key = eval_key(cfg, 0)
    t = cfg.train
    print(f"{args.config}: {t.test_episodes} test episodes, test_eps {t.test_eps}, backend {jax.default_backend()}, "
          f"JAX_DISABLE_MOST_OPTIMIZATIONS={os.environ.get('JAX_DISABLE_MOST_OPTIMIZATIONS', '0')}")
    times = {"a program per ε": [], "one program, ε an argument": []}
    ways = [("a program per ε", per_eps), ("one program, ε an argument", one_program)]
    for r in range(args.repeats):
        got = {}
        for name, way in (ways if r % 2 == 0 else ways[::-1]):
            jax.clear_caches()
            secs, got[name] = way(env, agent, t.test_episodes, t.test_eps, params, key)
            times[name].append(secs)
        a, b = got.values()
        assert a.keys() == b.keys()
        for eps in a:
            for k in a[eps]:
                np.testing.assert_array_equal(a[eps][k], b[eps][k], err_msg=f"eps {eps}: {k}")
    for name, secs in times.items():
        print(f"{name}: {', '.join(f'{s:.1f}' for s in secs)} s (compile and one call each)")
    ratio = [x / y for x, y in zip(times["a program per ε"], times["one program, ε an argument"])]
    print(f"ratio (per ε / one): {', '.join(f'{x:.2f}' for x in ratio)}; the same results both ways")


if __name__ == "__main__":
    main()
