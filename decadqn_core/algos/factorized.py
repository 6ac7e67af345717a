"""The value-based baselines: IQL, VDN, QMIX, QPLEX.

All four share the agent network and a double-Q target (the online agents pick the next
greedy action, the target agents value it); they differ only in how per-agent utilities
become the value that the TD target is written for.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from decadqn_core.algos import common as C
from decadqn_core.networks.mixers import QMixMixer, QPlexMixer


def _next_action(model, q, q_t, avail):
    return C.greedy(q if model.cfg.algo.double_q else q_t, avail)


def _agent_terms(model, params, target, tm):
    """(window, q, q_target, q at taken actions, next greedy action, target q at it)."""
    w = C.window(tm, model.burn_in)
    q = C.agent_q(model, params["agent"], tm)
    q_t = jax.lax.stop_gradient(C.agent_q(model, target["agent"], tm))
    a_next = jax.lax.stop_gradient(_next_action(model, q, q_t, w["avail"]))
    return w, q, q_t, C.take(q, w["action"]), a_next, C.take(q_t, a_next)


def iql_from_values(w, q_sel, q_next, gamma):
    """Independent TD per agent: q_sel, q_next [T', B, N] (q_next: target value of the next action)."""
    mask = C.td_mask(w)
    not_term = 1.0 - w["terminated"][:-1].astype(jnp.float32)
    y = jax.lax.stop_gradient(w["reward"][:-1, :, None] + gamma * not_term[..., None] * q_next[1:])
    sq = (y - q_sel[:-1]) ** 2
    loss_q = 0.5 * jnp.sum(sq * mask[..., None], (0, 1)) / jnp.maximum(jnp.sum(mask), 1.0)
    metrics = {
        "loss_u": jnp.mean(loss_q),
        "loss_q": loss_q,
        "residual": 2.0 * loss_q,
        "q_mean": C.masked_mean(jnp.mean(q_sel[:-1], -1), mask),
        "target_mean": C.masked_mean(jnp.mean(y, -1), mask),
        "td_steps": jnp.sum(mask),
    }
    return jnp.sum(loss_q), metrics


def team_td_from_values(w, q_tot, q_tot_next, q_sel, gamma):
    """TD on a team value: q_tot [T', B] at the taken joint action, q_tot_next [T', B] the target
    team value at the next greedy joint action; q_sel [T', B, N] only feeds the residual metric."""
    mask = C.td_mask(w)
    y = jax.lax.stop_gradient(C.bellman_target(w, q_tot_next, gamma))
    loss = 0.5 * C.masked_mean((y - q_tot[:-1]) ** 2, mask)
    n = q_sel.shape[-1]
    metrics = {
        "loss_u": loss,
        "loss_q": jnp.full((n,), loss),
        "residual": C.per_agent_metrics(y, q_sel, mask),
        "q_mean": C.masked_mean(jnp.mean(q_sel[:-1], -1), mask),
        "target_mean": C.masked_mean(y, mask),
        "td_steps": jnp.sum(mask),
    }
    return loss, metrics


def iql_loss(model, params, target, tm):
    w, _, _, q_sel, _, q_next = _agent_terms(model, params, target, tm)
    return iql_from_values(w, q_sel, q_next, model.gamma)


def vdn_loss(model, params, target, tm):
    w, _, _, q_sel, _, q_next = _agent_terms(model, params, target, tm)
    return team_td_from_values(w, jnp.sum(q_sel, -1), jnp.sum(q_next, -1), q_sel, model.gamma)


def qmix_loss(model, params, target, tm):
    w, _, _, q_sel, _, q_next = _agent_terms(model, params, target, tm)
    q_tot = model.critic.apply(params["critic"], q_sel, w["state"])
    q_tot_next = model.critic.apply(target["critic"], q_next, w["state"])
    return team_td_from_values(w, q_tot, q_tot_next, q_sel, model.gamma)


def qplex_loss(model, params, target, tm):
    w, q, q_t, q_sel, a_next, q_next = _agent_terms(model, params, target, tm)
    q_tot = model.critic.apply(params["critic"], q_sel, C.max_avail(q, w["avail"]), w["state"], w["action"])
    # max_i Q_i of the target mixer: the target network's (the reference) or the online
    # one's (algo.qplex_target_max: online, the authors' qplex_rnn2.py).
    v_next = C.max_avail(q if model.cfg.algo.qplex_target_max == "online" else q_t, w["avail"])
    q_tot_next = model.critic.apply(target["critic"], q_next, v_next, w["state"], a_next)
    return team_td_from_values(w, q_tot, q_tot_next, q_sel, model.gamma)


def build_qmix(spec, cfg):
    a = cfg.algo
    return QMixMixer(spec.num_agents, a.mixer_embed_dim, a.hypernet_hidden, a.mixer_init_scale)


def build_qplex(spec, cfg):
    a = cfg.algo
    return QPlexMixer(spec.num_agents, spec.num_actions, a.qplex_num_kernel, a.qplex_adv_hypernet_layers,
                      a.qplex_adv_hypernet_embed, a.qplex_hypernet_embed, a.qplex_init)


def init_qmix(mixer, key, spec):
    return mixer.init(key, jnp.zeros((1, spec.num_agents)), jnp.zeros((1, *spec.state_shape)))


def init_qplex(mixer, key, spec):
    n = spec.num_agents
    return mixer.init(key, jnp.zeros((1, n)), jnp.zeros((1, n)), jnp.zeros((1, *spec.state_shape)),
                      jnp.zeros((1, n), jnp.int32))
