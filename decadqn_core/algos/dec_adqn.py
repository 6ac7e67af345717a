"""Dec-ADQN (paper Eq. 3-4).

U is trained by TD toward y = r + gamma (1 - terminal) U_target(tau', s', pi_hat(tau')) with
pi_hat the masked greedy joint action of the decentralized Q_i (online by default, target
optionally); every Q_i regresses to the same stop-gradient y, or to stop-gradient
U(tau, s, u) in Remark 2's variance-reduced variant. U and the Q_i have separate optimizers
and gradient clips (see optim.py): their losses only meet through the stopped target.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from decadqn_core.algos import common as C
from decadqn_core.networks.critic import CriticU


def build_critic(spec, cfg):
    n, N = cfg.network, spec.num_agents
    state_width = n.critic_state_embed or N * n.hidden
    action_width = n.critic_action_embed or N * n.hidden
    # JaxMARL's ScannedRNN is as wide as its input; the paper's counts follow from that.
    gru_input = N * n.hidden + (action_width if n.action_into_rnn else 0)
    return CriticU(
        obs_kind=spec.obs_kind, state_kind=spec.state_kind, hidden=n.hidden, conv_channels=n.conv_channels,
        width=n.critic_width or gru_input, state_width=state_width, action_width=action_width,
        num_agents=N, num_actions=spec.num_actions, action_into_rnn=n.action_into_rnn,
        action_relu=n.action_embed_relu, mixer_layers=n.mixer_layers, mixer_hidden=n.mixer_hidden or 64 * (N + 1),
        init_style=n.critic_init, init_scale=n.critic_init_scale, gru_products=n.gru_products,
    )


def init_critic(critic, key, spec):
    T, B, N = 1, 1, spec.num_agents
    return critic.init(
        key, jnp.zeros((B, critic.width)), jnp.zeros((T, B, N, *spec.obs_shape)),
        jnp.zeros((T, B, *spec.state_shape)), jnp.zeros((T, B, N), jnp.int32),
        jnp.zeros((T, B, N), jnp.int32), jnp.zeros((T, B), bool),
    )


def critic_values(model, critic_params, tm, alt_action):
    """(U at taken actions, U at alt_action) over the post-burn-in window, each [T', B]; the
    second is None when alt_action is."""
    b = model.burn_in
    h = tm["h0_critic"]
    args = lambda sl, alt: (tm["obs"][sl], tm["state"][sl], tm["action"][sl], alt, tm["first"][sl])
    if b > 0:
        h, _, _ = model.critic.apply(critic_params, h, *args(slice(0, b), None))
        h = jax.lax.stop_gradient(h)
    _, u, u_alt = model.critic.apply(critic_params, h, *args(slice(b, None), alt_action))
    return u, u_alt


def greedy_history_values(model, critic_params, tm, pi_hat_all):
    """U over the whole sequence run on the greedy joint actions pi_hat_all [T, B, N] (burn-in
    included): the authors' target U (adqn_rnn322.py), whose recurrent history is what the
    greedy policy would have done, not what happened. [T', B]."""
    u, _ = critic_values(model, critic_params, dict(tm, action=pi_hat_all), None)
    return u


def loss_from_values(w, u, u_next, q_sel, gamma, variance_reduced=False, loss_norm="half_sum"):
    """The Dec-ADQN objective given network outputs over the window of T' steps.

    u [T', B]: U(tau_t, s_t, u_t); u_next [T', B]: U_target(tau_t, s_t, pi_hat(tau_t));
    q_sel [T', B, N]: Q_i(tau_i_t, u_i_t). loss_norm "half_sum": 1/2 MSE for U and for each
    agent, the agents' summed (each Q_i its own regression); "mean": plain MSE for U and the
    agents' MSE averaged over agents (adqn_rnn322.py), so each agent's gradient is 2/N of
    ours. Returns (loss, metrics); metrics["loss_q"] is per agent and sums to the agents' term.
    """
    mask = C.td_mask(w)
    y = jax.lax.stop_gradient(C.bellman_target(w, u_next, gamma))
    n_agents = q_sel.shape[-1]
    u_scale, q_scale = (0.5, 0.5) if loss_norm == "half_sum" else (1.0, 1.0 / n_agents)
    loss_u = u_scale * C.masked_mean((y - u[:-1]) ** 2, mask)
    q_target = jax.lax.stop_gradient(u[:-1]) if variance_reduced else y
    sq = (q_target[..., None] - q_sel[:-1]) ** 2
    loss_q = q_scale * jnp.sum(sq * mask[..., None], (0, 1)) / jnp.maximum(jnp.sum(mask), 1.0)
    metrics = {
        "loss_u": loss_u,
        "loss_q": loss_q,
        "residual": C.per_agent_metrics(y, q_sel, mask),
        "q_mean": C.masked_mean(jnp.mean(q_sel[:-1], -1), mask),
        "u_mean": C.masked_mean(u[:-1], mask),
        "target_mean": C.masked_mean(y, mask),
        "td_steps": jnp.sum(mask),
    }
    return loss_u + jnp.sum(loss_q), metrics


def loss(model, params, target, tm):
    algo = model.cfg.algo
    w = C.window(tm, model.burn_in)
    q = C.agent_q(model, params["agent"], tm)
    q_sel = C.take(q, w["action"])
    q_src = q if algo.greedy_from == "online" else C.agent_q(model, target["agent"], tm)
    pi_hat = jax.lax.stop_gradient(C.greedy(q_src, w["avail"]))
    u, _ = critic_values(model, params["critic"], tm, None)
    if algo.target_u_history == "greedy":
        src = params["agent"] if algo.greedy_from == "online" else target["agent"]
        q_all = q_src if model.burn_in == 0 else \
            model.agent.apply(src, tm["h0_agents"], tm["obs"], C.agent_resets(tm))[1]
        pi_all = jax.lax.stop_gradient(C.greedy(q_all, tm["avail"]))
        u_next = greedy_history_values(model, target["critic"], tm, pi_all)
    else:
        _, u_next = critic_values(model, target["critic"], tm, pi_hat)
    return loss_from_values(w, u, u_next, q_sel, model.gamma, algo.variance_reduced, algo.loss_norm)
