"""What a trained policy does in its tests: greedy, ε-greedy and random, side by side.

    .venv/bin/python benchmarks/greedy_stall.py [--config smoke/overcooked_v2_cramped_room] [--set k=v ...]

Trains one fused run of the config, then plays `--envs` test episodes from the same key at
each ε of `--eps` with the final parameters and prints, per ε, the sparse and shaped return
(mean, s.d., distinct values) and each agent's action histogram; for the greedy test also
whether every env played the same actions, and agent 0's first and last actions. This is
how the demo's greedy 0.0 on cramped_room was diagnosed (docs/testing.md).
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core import config as C
from decadqn_core.acting import select_actions
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import resolve
from decadqn_core.rollout import init_carry


def play(env, agent, params, eps: float, n: int, key):
    """n episodes from one key at exploration eps: returns, shaped returns, actions [T, n, N]."""
    k_reset, k_run = jax.random.split(key)
    carry = init_carry(env, agent, k_reset, n)

    def body(c, k):
        carry, active, ret, shaped = c
        k_act, k_env = jax.random.split(k)
        ts = carry.ts
        h, action = select_actions(agent, params, carry.h, ts.obs, ts.first, ts.avail, eps, k_act)
        env_state, nts = jax.vmap(env.step)(jax.random.split(k_env, n), carry.env_state, action)
        act = active.astype(jnp.float32)
        ret, shaped = ret + act * nts.reward, shaped + act * nts.shaped_reward
        active = active & ~(nts.terminated | nts.truncated)
        return (carry._replace(env_state=env_state, ts=nts, h=h), active, ret, shaped), action

    init = (carry, jnp.ones((n,), bool), jnp.zeros((n,)), jnp.zeros((n,)))
    run = jax.jit(lambda: jax.lax.scan(body, init, jax.random.split(k_run, env.spec.max_steps)))
    (_, _, ret, shaped), actions = run()
    return np.asarray(ret), np.asarray(shaped), np.asarray(actions)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="smoke/overcooked_v2_cramped_room")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--eps", type=float, nargs="+", default=[0.0, 0.01, 0.05, 1.0])
    args = ap.parse_args()
    cfg = C.load(resolve(args.config), args.set + ["run.progress_bar=false"])
    trainer = FusedTrainer(cfg)
    started = time.perf_counter()
    out = trainer.train()
    print(f"{args.config} {' '.join(args.set)}: trained {cfg.train.total_timesteps} env steps in "
          f"{time.perf_counter() - started:.0f} s; greedy tests (env steps, return, shaped): "
          f"{[(r['env_steps'], round(r['test_return'], 2), round(r['test_shaped_return'], 2)) for r in out['tests']]}")
    params = trainer.final_state.train.params["agent"]
    for eps in args.eps:
        ret, shaped, acts = play(trainer.env, trainer.agent, params, eps, args.envs, jax.random.PRNGKey(123))
        print(f"eps={eps}: return mean {ret.mean():.2f} sd {ret.std():.2f} (distinct {np.unique(ret)[:10].tolist()}), "
              f"shaped mean {shaped.mean():.2f}")
        for i in range(acts.shape[2]):
            hist = np.bincount(acts[:, :, i].ravel(), minlength=trainer.env.spec.num_actions)
            print(f"   agent {i} actions: {hist.tolist()}")
        if eps == 0.0:
            print(f"   every env played the same actions: {bool((acts == acts[:, :1]).all())}")
            print(f"   agent 0, env 0, first 30 actions: {acts[:30, 0, 0].tolist()}")
            print(f"   agent 0, env 0, last 30 actions: {acts[-30:, 0, 0].tolist()}")


if __name__ == "__main__":
    main()
