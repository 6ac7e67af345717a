"""Every loss on a tiny batch, against numbers worked out by hand in the comments."""
import jax.numpy as jnp
import numpy as np

from decadqn_core.algos import common as C
from decadqn_core.algos.dec_adqn import loss_from_values as dec_adqn_loss
from decadqn_core.algos.factorized import iql_from_values, team_td_from_values

GAMMA = 0.5


def window(reward, terminated, truncated=None, valid=None):
    """One sequence (B=1) of T' steps, time-major."""
    T = len(reward)
    col = lambda x, dt: jnp.asarray(np.asarray(x, dt).reshape(T, 1))
    return {
        "reward": col(reward, np.float32),
        "terminated": col(terminated, bool),
        "truncated": col(truncated if truncated is not None else [False] * T, bool),
        "valid": col(valid if valid is not None else [True] * T, bool),
    }


def col(x):
    return jnp.asarray(np.asarray(x, np.float32).reshape(len(x), 1))


def agents(*per_agent):
    """[T', 1, N] from N lists."""
    return jnp.asarray(np.stack(per_agent, -1).astype(np.float32)[:, None, :])


def test_dec_adqn_hand_computed():
    # T'=4 steps, rewards 1, 2, 3, (4); step 1 terminates the episode (step 2 starts a new one).
    w = window([1, 2, 3, 4], [False, True, False, False])
    u = col([0.5, 1.0, 2.0, 9.0])        # U(tau_t, s_t, u_t)
    u_next = col([7.0, 4.0, 6.0, 8.0])   # U_target(tau_t, s_t, pi_hat(tau_t))
    q = agents([1.0, 2.0, 3.0, 0.0], [0.0, 0.0, 0.0, 0.0])
    loss, m = dec_adqn_loss(w, u, u_next, q, GAMMA)
    # y_0 = 1 + 0.5*4 = 3 ; y_1 = 2 (terminal: no bootstrap from 6) ; y_2 = 3 + 0.5*8 = 7
    y = np.array([3.0, 2.0, 7.0])
    np.testing.assert_allclose(float(m["target_mean"]), y.mean(), rtol=1e-6)
    # L_U = 1/2 mean((3-0.5)^2, (2-1)^2, (7-2)^2) = 1/2 * (6.25 + 1 + 25)/3 = 5.375
    np.testing.assert_allclose(float(m["loss_u"]), 5.375, rtol=1e-6)
    # L_Q0 = 1/2 mean((3-1)^2, (2-2)^2, (7-3)^2) = 1/2 * 20/3 ; L_Q1 = 1/2 * (9+4+49)/3
    np.testing.assert_allclose(np.asarray(m["loss_q"]), [10 / 3, 31 / 3], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m["residual"]), [20 / 3, 62 / 3], rtol=1e-6)
    np.testing.assert_allclose(float(loss), 5.375 + 10 / 3 + 31 / 3, rtol=1e-6)


def test_dec_adqn_authors_loss_norm_hand_computed():
    # algo.loss_norm: mean (adqn_rnn322.py): plain MSE for U, the agents' MSE averaged over the
    # N = 2 agents; the same batch as test_dec_adqn_hand_computed.
    w = window([1, 2, 3, 4], [False, True, False, False])
    u = col([0.5, 1.0, 2.0, 9.0])
    q = agents([1.0, 2.0, 3.0, 0.0], [0.0, 0.0, 0.0, 0.0])
    loss, m = dec_adqn_loss(w, u, col([7.0, 4.0, 6.0, 8.0]), q, GAMMA, loss_norm="mean")
    # L_U = mean((3-0.5)^2, (2-1)^2, (7-2)^2) = 32.25/3 = 10.75
    np.testing.assert_allclose(float(m["loss_u"]), 10.75, rtol=1e-6)
    # L_Q = 1/2 * (MSE_0 + MSE_1) = 1/2 * (20/3 + 62/3): each agent's share is MSE_i / 2
    np.testing.assert_allclose(np.asarray(m["loss_q"]), [10 / 3, 31 / 3], rtol=1e-6)
    np.testing.assert_allclose(float(loss), 10.75 + 41 / 3, rtol=1e-6)
    # With three agents ours (1/2 each, summed) and theirs (1/3 each) differ: N/2 = 1.5.
    q3 = agents([1.0, 2.0, 3.0, 0.0], [0.0, 0.0, 0.0, 0.0], [3.0, 2.0, 6.0, 0.0])
    _, ours = dec_adqn_loss(w, u, col([7.0, 4.0, 6.0, 8.0]), q3, GAMMA)
    _, theirs = dec_adqn_loss(w, u, col([7.0, 4.0, 6.0, 8.0]), q3, GAMMA, loss_norm="mean")
    np.testing.assert_allclose(np.asarray(ours["loss_q"]) / np.asarray(theirs["loss_q"]), [1.5] * 3, rtol=1e-6)


def test_dec_adqn_variance_reduced_regresses_to_u():
    w = window([1, 2, 3, 4], [False, True, False, False])
    u = col([0.5, 1.0, 2.0, 9.0])
    q = agents([1.0, 2.0, 3.0, 0.0], [0.0, 0.0, 0.0, 0.0])
    _, m = dec_adqn_loss(w, u, col([7.0, 4.0, 6.0, 8.0]), q, GAMMA, variance_reduced=True)
    # Remark 2: targets are U itself: L_Q0 = 1/2 mean((0.5-1)^2, (1-2)^2, (2-3)^2) = 1/2 * 2.25/3
    np.testing.assert_allclose(np.asarray(m["loss_q"]), [0.375, 0.5 * (0.25 + 1 + 4) / 3], rtol=1e-6)
    # U's own loss and the residual against y do not change.
    np.testing.assert_allclose(float(m["loss_u"]), 5.375, rtol=1e-6)


def test_truncated_step_has_no_target_but_terminated_does():
    # Step 0 ends by time limit only: its successor is the reset observation, so no target at all.
    # Step 1 is an ordinary step, step 2 terminates: target = reward only.
    w = window([5, 1, 2, 0], [False, False, True, False], truncated=[True, False, False, False])
    mask = np.asarray(C.td_mask(w))[:, 0]
    np.testing.assert_array_equal(mask, [0, 1, 1])
    u = col([0, 0, 0, 0])
    u_next = col([0, 0, 10, 20])
    _, m = dec_adqn_loss(w, u, u_next, agents([0] * 4, [0] * 4), GAMMA)
    # y_1 = 1 + 0.5*10 = 6 ; y_2 = 2 (terminated) -> L_U = 1/2 (36 + 4)/2 = 10
    np.testing.assert_allclose(float(m["loss_u"]), 10.0, rtol=1e-6)
    assert float(m["td_steps"]) == 2


def test_truncated_and_terminated_together_is_terminal():
    w = window([3, 0], [True, False], truncated=[True, False])
    np.testing.assert_array_equal(np.asarray(C.td_mask(w))[:, 0], [1])
    _, m = dec_adqn_loss(w, col([1, 0]), col([0, 100]), agents([0, 0], [0, 0]), GAMMA)
    np.testing.assert_allclose(float(m["loss_u"]), 0.5 * (3 - 1) ** 2, rtol=1e-6)


def test_padding_is_masked():
    # A sequence that starts with two padding steps (an env's first rollout).
    w = window([9, 9, 1, 2], [False] * 4, valid=[False, False, True, True])
    np.testing.assert_array_equal(np.asarray(C.td_mask(w))[:, 0], [0, 0, 1])
    _, m = dec_adqn_loss(w, col([0, 0, 0, 0]), col([50, 50, 0, 4]), agents([0] * 4, [0] * 4), GAMMA)
    # only y_2 = 1 + 0.5*4 = 3 counts: L_U = 4.5
    np.testing.assert_allclose(float(m["loss_u"]), 4.5, rtol=1e-6)


def test_iql_hand_computed():
    w = window([1, 2, 0], [False, True, False])
    q_sel = agents([1.0, 1.0, 0.0], [2.0, 0.0, 0.0])
    q_next = agents([0.0, 4.0, 6.0], [0.0, 2.0, 8.0])
    loss, m = iql_from_values(w, q_sel, q_next, GAMMA)
    # agent 0: y = (1 + 0.5*4, 2) = (3, 2): L = 1/2 mean(4, 1) = 1.25
    # agent 1: y = (1 + 0.5*2, 2) = (2, 2): L = 1/2 mean(0, 4) = 1.0
    np.testing.assert_allclose(np.asarray(m["loss_q"]), [1.25, 1.0], rtol=1e-6)
    np.testing.assert_allclose(float(loss), 2.25, rtol=1e-6)


def test_team_td_hand_computed_vdn_sum():
    # VDN's team value is the sum of the utilities.
    w = window([1, 2, 0], [False, False, True])
    q_sel = agents([1.0, 0.5, 0.0], [1.0, 0.5, 0.0])
    q_next = agents([0.0, 3.0, 1.0], [0.0, 1.0, 1.0])
    loss, m = team_td_from_values(w, jnp.sum(q_sel, -1), jnp.sum(q_next, -1), q_sel, GAMMA)
    # y_0 = 1 + 0.5*(3+1) = 3, y_1 = 2 + 0.5*(1+1) = 3 ; Q_tot = (2, 1): L = 1/2 mean(1, 4) = 1.25
    np.testing.assert_allclose(float(loss), 1.25, rtol=1e-6)
    # residual of Q_0 against y: mean((3-1)^2, (3-0.5)^2) = (4 + 6.25)/2
    np.testing.assert_allclose(np.asarray(m["residual"]), [5.125, 5.125], rtol=1e-6)


def test_greedy_respects_masks():
    q = jnp.asarray([[5.0, 1.0, 3.0], [0.0, -1.0, -2.0]])
    avail = jnp.asarray([[False, True, True], [False, False, True]])
    np.testing.assert_array_equal(np.asarray(C.greedy(q, avail)), [2, 2])
    np.testing.assert_allclose(np.asarray(C.max_avail(q, avail)), [3.0, -2.0])


def test_bellman_target_gamma_one_and_zero():
    w = window([1, 1, 1], [False, False, False])
    nxt = col([0, 10, 20])
    np.testing.assert_allclose(np.asarray(C.bellman_target(w, nxt, 1.0))[:, 0], [11, 21])
    np.testing.assert_allclose(np.asarray(C.bellman_target(w, nxt, 0.0))[:, 0], [1, 1])
