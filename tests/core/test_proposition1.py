"""Proposition 1, learned: with a fixed U and a fixed behaviour distribution, each trained
Q_i is the conditional expectation E[y | tau_i, u_i] of the shared target.

Two-step episodes on the climbing-game payoff: step 0 is the matrix game (reward
payoff[u_0][u_1], not terminal); step 1 has random observations and state, so the bootstrap
y = r + gamma U_target(tau', s', pi_hat(tau')) varies from sample to sample. The target
networks never sync (U fixed) and pi_hat comes from the fixed target agents, so y is a fixed
function of each sample. The joint actions follow a correlated behaviour distribution given by
exact counts, so the loss is the expectation itself and E[y | u_i] is a weighted average.
"""
from helpers import CLIMB, learner_for
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core.algos import common as AC
from decadqn_core.algos.dec_adqn import critic_values

COUNTS = np.array([[3, 1, 0], [1, 2, 1], [2, 1, 5]])  # behaviour p(u_0, u_1) = COUNTS / 16
REPEATS = 4
STEPS = 2500


def _batch(key):
    pairs = [(a, b) for a in range(3) for b in range(3) for _ in range(COUNTS[a, b])] * REPEATS
    B = len(pairs)
    acts = np.zeros((B, 2, 2), np.int32)
    acts[:, 0] = np.asarray(pairs)
    reward = np.zeros((B, 2), np.float32)
    reward[:, 0] = [CLIMB[a][b] for a, b in pairs]
    k1, k2 = jax.random.split(key)
    obs = np.zeros((B, 2, 2, 2), np.float32)
    obs[:, 0] = np.eye(2)  # step 0: each agent sees only its id
    obs[:, 1] = np.asarray(jax.random.normal(k1, (B, 2, 2)))
    state = np.ones((B, 2, 1), np.float32)
    state[:, 1] = np.asarray(jax.random.normal(k2, (B, 1)))
    first = np.zeros((B, 2), bool)
    first[:, 0] = True
    return {
        "obs": jnp.asarray(obs), "state": jnp.asarray(state), "action": jnp.asarray(acts),
        "avail": jnp.ones((B, 2, 2, 3), bool), "reward": jnp.asarray(reward),
        "terminated": jnp.zeros((B, 2), bool), "truncated": jnp.zeros((B, 2), bool),
        "first": jnp.asarray(first), "valid": jnp.ones((B, 2), bool),
        "h0_agents": jnp.zeros((B, 2, 16)), "h0_critic": jnp.zeros((B, 32)),
        "param_version": jnp.zeros((B,), jnp.int32),
    }, pairs


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_trained_q_i_is_the_conditional_expectation_of_y():
    cfg = C.from_dict({
        "env": {"name": "matrix_game", "payoff": CLIMB, "rew_shaping_horizon": 0},
        "network": {"hidden": 16},
        "algo": {"name": "dec_adqn", "greedy_from": "target"},
        "train": {"num_envs": 1, "num_steps": 1, "total_timesteps": STEPS, "num_epochs": 1,
                  "lr": 3e-2, "lr_linear_decay": True, "max_grad_norm": 100.0,
                  "target_update_interval": 10 ** 6, "gamma": 0.9, "test_interval": 0},
    })
    learner, spec = learner_for(cfg)
    state = learner.init(jax.random.PRNGKey(0))
    batch, pairs = _batch(jax.random.PRNGKey(1))
    tm = AC.time_major(batch)
    model = learner.model

    # y per sample from the fixed target networks.
    q_t = AC.agent_q(model, state.target["agent"], tm)
    pi_hat = AC.greedy(q_t, tm["avail"])
    _, u_next = critic_values(model, state.target["critic"], tm, pi_hat)
    y = np.asarray(tm["reward"][0] + 0.9 * u_next[1])
    acts = np.asarray(pairs)
    exact = [[y[acts[:, i] == u].mean() for u in range(3)] for i in range(2)]

    update = jax.jit(learner.update)
    for k in jax.random.split(jax.random.PRNGKey(2), STEPS):
        state, metrics = update(state, batch, k)
    q = np.asarray(AC.agent_q(model, state.params["agent"], tm))[0, 0]  # [N, A] at step 0 (same for all)
    np.testing.assert_allclose(q, np.asarray(exact), atol=1e-2)
    # The targets really needed conditioning: the unconditional mean is far from each E[y | u_i].
    assert np.max(np.abs(np.asarray(exact) - y.mean())) > 1.0
    # y varies within each (u_0, u_1) cell, so this is a projection, not a lookup of fixed rewards.
    assert np.std(y[(acts[:, 0] == 2) & (acts[:, 1] == 2)]) > 1e-3
    # At the projection the residual is the conditional variance of y given u_i.
    cond_var = [np.mean([(y[j] - exact[i][acts[j, i]]) ** 2 for j in range(len(y))]) for i in range(2)]
    np.testing.assert_allclose(np.asarray(metrics["residual"]), cond_var, rtol=1e-2)
