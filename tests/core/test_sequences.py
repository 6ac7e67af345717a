"""Rollouts cut into the stored sequences of the contract, on the real OvercookedV2 env with
episodes short enough (5 steps) that sequences cross episode boundaries."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core import sequences as S
from decadqn_core.algos.common import td_mask, time_major, window
from decadqn_core.envs import make_env
from decadqn_core.rollout import init_carry, make_rollout
from decadqn_core.update import build

K, E, BURN = 4, 2, 2


@functools.lru_cache(maxsize=1)
def _run(rollouts=6):
    cfg = C.from_dict({"env": {"name": "overcooked_v2", "layout": "cramped_room", "max_steps": 5},
                       "network": {"hidden": 8, "conv_channels": 2},
                       "train": {"num_envs": E, "num_steps": K, "burn_in": BURN, "test_interval": 0}})
    env = make_env(cfg.env)
    learner = build(cfg, env.spec)
    params = learner.init(jax.random.PRNGKey(0)).params["agent"]
    rollout = jax.jit(make_rollout(env, learner.model.agent, cfg, K))
    carry = init_carry(env, learner.model.agent, jax.random.PRNGKey(1), E)
    tail = S.init_tail(env.spec, 8, E, BURN)
    seqs, recs = [], []
    for i in range(rollouts):
        carry, records, _ = rollout(params, carry, i * K * E, 0.5, jax.random.PRNGKey(10 + i))
        seq, tail = S.cut(tail, records, 16, i)
        seqs.append(jax.device_get(seq))
        recs.append(jax.device_get(records))
    return cfg, learner, params, seqs, recs


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_sequences_follow_the_contract():
    cfg, learner, params, seqs, recs = _run()
    T = S.sequence_length(K, BURN)
    spec = S.sequence_spec(make_env(cfg.env).spec, 8, 16, K, BURN)
    for seq in seqs:
        assert set(seq) == set(S.SEQUENCE_FIELDS)
        for name, (shape, dtype) in spec.items():
            assert seq[name].shape == (E, *shape), name
            assert seq[name].dtype == np.dtype(dtype), name
        assert seq["obs"].shape[1] == T


def test_consecutive_sequences_overlap_by_burn_in_plus_one():
    _, _, _, seqs, _ = _run()
    L = BURN + 1
    for prev, cur in zip(seqs, seqs[1:]):
        for k in ("obs", "action", "reward", "first", "terminated", "truncated", "valid"):
            np.testing.assert_array_equal(cur[k][:, :L], prev[k][:, -L:])
    # The first sequence of each env starts with padding.
    assert not seqs[0]["valid"][:, :L].any() and seqs[0]["valid"][:, L:].all()
    assert seqs[0]["first"][:, L].all()


def test_first_follows_every_episode_end():
    _, _, _, seqs, _ = _run()
    ends = 0
    for seq in seqs:
        v = seq["valid"]
        done = seq["terminated"] | seq["truncated"]
        both = v[:, :-1] & v[:, 1:]
        np.testing.assert_array_equal(seq["first"][:, 1:][both], done[:, :-1][both])
        ends += int(done[v].sum())
        # OvercookedV2 ends only by time limit: every 5th step, never terminated.
        assert not seq["terminated"].any()
    assert ends > 0


def test_every_transition_has_a_loss_in_exactly_one_sequence():
    _, _, _, seqs, recs = _run()
    # Loss steps of each sequence, in order, against the rollout records they came from.
    got_rewards, got_actions = [], []
    for seq in seqs:
        w = window(time_major(jax.tree_util.tree_map(jnp.asarray, seq)), BURN)
        T1 = w["valid"].shape[0] - 1
        has_successor = np.asarray(w["valid"][:-1] & w["valid"][1:])
        got_rewards.append(np.where(has_successor, np.asarray(w["reward"][:-1]), np.nan))
        got_actions.append(np.asarray(w["action"][:-1]))
        assert T1 == K
    # Window step j of sequence i is global step i*K - 1 + j.
    all_rewards = np.concatenate([r["reward"] for r in recs], 0)  # [steps, E]
    flat = np.concatenate(got_rewards, 0)  # [rollouts*K, E], global steps -1 .. last-1
    np.testing.assert_array_equal(flat[1:], all_rewards[:-1])
    assert flat.shape[0] == all_rewards.shape[0]
    assert np.isnan(flat[0]).all()  # global step -1 is padding
    # Truncated steps keep a record but no TD target.
    for seq in seqs:
        w = window(time_major(jax.tree_util.tree_map(jnp.asarray, seq)), BURN)
        mask = np.asarray(td_mask(w))
        assert not mask[np.asarray(w["truncated"][:-1])].any()


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_stored_initial_state_is_the_agents_state_at_that_step():
    cfg, learner, params, seqs, recs = _run()
    agent = learner.model.agent
    obs = jnp.concatenate([jnp.asarray(r["obs"]) for r in recs], 0)  # [steps, E, N, ...]
    first = jnp.concatenate([jnp.asarray(r["first"]) for r in recs], 0)
    for i, seq in enumerate(seqs[1:], start=1):
        start = i * K - (BURN + 1)  # global index of the sequence's record 0
        h, _ = agent.apply(params, agent.initial_state((E,)), obs[:start], first[:start])
        np.testing.assert_allclose(seq["h0_agents"], np.asarray(h), atol=1e-5)
