"""Stepping E vectorised environments for K steps with the agents' policy, in one jitted scan.

Used by the fused trainer and by the distributed actors alike. Each step record holds what
the sequence contract needs at time t (observation, state, mask, `first`, action) plus the
outcome of the action (team reward with the annealed shaping bonus, terminated, truncated)
and the agents' recurrent state before the step, so any step can start a stored sequence.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from decadqn_core.acting import select_actions, shaping_coef
from decadqn_core.config import Config
from decadqn_core.envs.base import EnvAdapter, TimeStep
from decadqn_core.networks.agent import AgentNetwork


class Carry(NamedTuple):
    env_state: Any
    ts: TimeStep  # [E] current time step (its obs not yet acted on)
    h: jax.Array  # [E, N, H] agents' recurrent state before ts
    ep_return: jax.Array  # [E] sparse return of the running episode
    ep_shaped: jax.Array  # [E]
    ep_len: jax.Array  # [E]


RECORD_FIELDS = ("obs", "state", "avail", "first", "action", "reward", "terminated", "truncated", "valid", "h")


def init_carry(env: EnvAdapter, agent: AgentNetwork, key, num_envs: int) -> Carry:
    return init_carry_program(env, agent, num_envs)(key)


def init_carry_program(env: EnvAdapter, agent: AgentNetwork, num_envs: int):
    """key -> Carry, jitted. One program: run eagerly, the vmapped reset is an op, and an XLA
    compile, per array."""
    return jax.jit(lambda k: _init_carry(env, agent, k, num_envs))


def _init_carry(env: EnvAdapter, agent: AgentNetwork, key, num_envs: int) -> Carry:
    env_state, ts = jax.vmap(env.reset)(jax.random.split(key, num_envs))
    # Strongly typed: SMAX's reset returns a weakly typed int (the heuristic enemy's
    # last_attacked_enemy) that a step returns strong, so the second call of a jitted rollout
    # or fused chunk saw a new signature and compiled again (~20 s per SMAX run on CPU).
    env_state, ts = jax.tree_util.tree_map(lambda x: jnp.asarray(x, x.dtype), (env_state, ts))
    zeros = jnp.zeros((num_envs,), jnp.float32)
    return Carry(env_state, ts, agent.initial_state((num_envs,)), zeros, zeros, jnp.zeros((num_envs,), jnp.int32))


def make_rollout(env: EnvAdapter, agent: AgentNetwork, cfg: Config, num_steps: int):
    """rollout(agent_params, carry, env_step, eps, key) -> (carry, records [K, E, ...], stats [K, E])."""

    def one_step(agent_params, eps, carry_step, key):
        carry, env_step = carry_step
        k_act, k_env = jax.random.split(key)
        ts = carry.ts
        E = ts.first.shape[0]
        h, action = select_actions(agent, agent_params, carry.h, ts.obs, ts.first, ts.avail, eps, k_act)
        env_state, nts = jax.vmap(env.step)(jax.random.split(k_env, E), carry.env_state, action)
        coef = shaping_coef(cfg, env_step)
        reward = nts.reward + coef * nts.shaped_reward
        done = nts.terminated | nts.truncated
        ep_return = carry.ep_return + nts.reward
        ep_shaped = carry.ep_shaped + nts.shaped_reward
        ep_len = carry.ep_len + 1
        record = {
            "obs": ts.obs, "state": ts.state, "avail": ts.avail, "first": ts.first, "action": action,
            "reward": reward.astype(jnp.float32), "terminated": nts.terminated, "truncated": nts.truncated,
            "valid": jnp.ones_like(ts.first), "h": carry.h,
        }
        stats = {
            "done": done, "return": ep_return, "shaped_return": ep_shaped, "won": nts.won & done,
            "length": ep_len,
        }
        zero = jnp.zeros_like(ep_return)
        new = Carry(
            env_state, nts, h,
            jnp.where(done, zero, ep_return), jnp.where(done, zero, ep_shaped),
            jnp.where(done, 0, ep_len),
        )
        return (new, env_step + E), (record, stats)

    def rollout(agent_params, carry: Carry, env_step, eps, key):
        if cfg.train.reset_every_rollout:
            # Episode-aligned: the running episodes are dropped unfinished (JaxMARL's
            # `batch_reset` at every update), so every record sequence starts at a first step.
            key, k_reset = jax.random.split(key)
            carry = init_carry(env, agent, k_reset, carry.ts.first.shape[0])
        keys = jax.random.split(key, num_steps)
        step = lambda c, k: one_step(agent_params, eps, c, k)
        (carry, _), (records, stats) = jax.lax.scan(step, (carry, jnp.asarray(env_step, jnp.int32)), keys)
        return carry, records, stats

    return rollout


def episode_summary(stats: dict) -> dict:
    """Sums over the episodes that ended in a rollout (the host divides by `episodes`)."""
    done = stats["done"].astype(jnp.float32)
    return {
        "episodes": jnp.sum(done),
        "return_sum": jnp.sum(stats["return"] * done),
        "shaped_return_sum": jnp.sum(stats["shaped_return"] * done),
        "won_sum": jnp.sum(stats["won"].astype(jnp.float32)),
        "length_sum": jnp.sum(stats["length"] * done),
    }


def make_evaluate(env: EnvAdapter, agent: AgentNetwork, num_envs: int, eps: float = 0.0):
    """Decentralized test: the first episode of each of num_envs envs; greedy at eps=0 (the
    paper's test), ε-greedy otherwise, and eps=1 is the uniformly random policy (the baseline
    a learned return is read against)."""
    steps = env.spec.max_steps

    def evaluate(agent_params, key):
        k_reset, k_run = jax.random.split(key)
        carry = init_carry(env, agent, k_reset, num_envs)
        zeros = jnp.zeros((num_envs,), jnp.float32)

        def body(c, k):
            carry, active, ret, shaped, won = c
            k_act, k_env = jax.random.split(k)
            ts = carry.ts
            h, action = select_actions(agent, agent_params, carry.h, ts.obs, ts.first, ts.avail, eps, k_act)
            env_state, nts = jax.vmap(env.step)(jax.random.split(k_env, num_envs), carry.env_state, action)
            act = active.astype(jnp.float32)
            ret = ret + act * nts.reward
            shaped = shaped + act * nts.shaped_reward
            won = won | (active & nts.won)
            active = active & ~(nts.terminated | nts.truncated)
            return (carry._replace(env_state=env_state, ts=nts, h=h), active, ret, shaped, won), None

        init = (carry, jnp.ones((num_envs,), bool), zeros, zeros, jnp.zeros((num_envs,), bool))
        (_, _, ret, shaped, won), _ = jax.lax.scan(body, init, jax.random.split(k_run, steps))
        # The spread over the test envs says how many episodes the mean is worth: 0 when a
        # deterministic layout and a greedy policy make every env play the same one.
        return {"test_return": jnp.mean(ret), "test_shaped_return": jnp.mean(shaped),
                "test_win_rate": jnp.mean(won.astype(jnp.float32)), "test_return_std": jnp.std(ret)}

    return evaluate


def make_tests(env: EnvAdapter, agent: AgentNetwork, num_envs: int, test_eps: float = 0.0, seeds: int = 1):
    """The test of every mode and the random baseline under its protocol, as (test, random):
    host functions of (agent_params, key). test is the greedy test, plus at test_eps > 0 an
    ε-greedy one on the same key whose results are named test_eps_* (test_eps_return, ...);
    random is eps=1. All are calls of one jitted evaluation with ε an argument, so a run
    compiles its test scan once rather than once per ε (a compile of a whole episode's scan,
    seconds on a CPU, costs more than running it). seeds > 1: params and key carry a leading
    seed axis (the fused trainer's vmapped seeds); ε is shared."""
    def evaluate(agent_params, key, eps):
        return make_evaluate(env, agent, num_envs, eps)(agent_params, key)

    program = jax.jit(jax.vmap(evaluate, in_axes=(0, 0, None)) if seeds > 1 else evaluate)

    def test(agent_params, key):
        res = program(agent_params, key, 0.0)
        if test_eps > 0:
            res.update({"test_eps_" + k[len("test_"):]: v for k, v in program(agent_params, key, test_eps).items()})
        return res

    def random(agent_params, key):
        return program(agent_params, key, 1.0)

    return test, random


def random_keys(test: dict) -> dict:
    """A test result of the random policy under the names the summaries give it."""
    return {"random_" + k: float(v) for k, v in test.items()}


def final_test_summary(last: dict | None, baseline: dict, test_eps: float) -> dict:
    """The summary's test fields, in every mode: the last test row's returns (None without
    one), the ε-greedy return where the protocol ran one, and the random baseline beside."""
    last = last or {}
    out = {"final_test_return": last.get("test_return"), "final_test_win_rate": last.get("test_win_rate"),
           "final_test_shaped_return": last.get("test_shaped_return")}
    if "test_eps_return" in last:
        out.update(final_test_eps_return=last["test_eps_return"], test_eps=test_eps)
    return {**out, **baseline}
