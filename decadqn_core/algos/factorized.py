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
    w = C.window(tm, model.burn_in)
    q = C.agent_q(model, params["agent"], tm)
    q_t = jax.lax.stop_gradient(C.agent_q(model, target["agent"], tm))
    a_next = jax.lax.stop_gradient(_next_action(model, q, q_t, w["avail"]))
    return w, C.td_mask(w), q, q_t, C.take(q, w["action"]), a_next, C.take(q_t, a_next)


def _team_metrics(loss_tot, y, q_sel, mask, n):
    return {
        "loss_u": loss_tot,
        "loss_q": jnp.full((n,), loss_tot),
        "residual": C.per_agent_metrics(y, q_sel, mask),
        "q_mean": C.masked_mean(jnp.mean(q_sel[:-1], -1), mask),
        "target_mean": C.masked_mean(y, mask),
        "td_steps": jnp.sum(mask),
    }


def iql_loss(model, params, target, tm):
    w, mask, _, _, q_sel, _, q_next = _agent_terms(model, params, target, tm)
    not_term = 1.0 - w["terminated"][:-1].astype(jnp.float32)
    y = w["reward"][:-1, :, None] + model.gamma * not_term[..., None] * q_next[1:]
    y = jax.lax.stop_gradient(y)
    sq = (y - q_sel[:-1]) ** 2
    denom = jnp.maximum(jnp.sum(mask), 1.0)
    loss_q = 0.5 * jnp.sum(sq * mask[..., None], (0, 1)) / denom
    team_y = jax.lax.stop_gradient(C.bellman_target(w, jnp.mean(q_next, -1), model.gamma))
    metrics = {
        "loss_u": jnp.mean(loss_q),
        "loss_q": loss_q,
        "residual": loss_q * 2.0,
        "q_mean": C.masked_mean(jnp.mean(q_sel[:-1], -1), mask),
        "target_mean": C.masked_mean(team_y, mask),
        "td_steps": jnp.sum(mask),
    }
    return jnp.sum(loss_q), metrics


def vdn_loss(model, params, target, tm):
    w, mask, _, _, q_sel, _, q_next = _agent_terms(model, params, target, tm)
    y = jax.lax.stop_gradient(C.bellman_target(w, jnp.sum(q_next, -1), model.gamma))
    loss = 0.5 * C.masked_mean((y - jnp.sum(q_sel, -1)[:-1]) ** 2, mask)
    return loss, _team_metrics(loss, y, q_sel, mask, model.spec.num_agents)


def qmix_loss(model, params, target, tm):
    w, mask, _, _, q_sel, _, q_next = _agent_terms(model, params, target, tm)
    q_tot = model.critic.apply(params["critic"], q_sel, w["state"])
    q_tot_next = model.critic.apply(target["critic"], q_next, w["state"])
    y = jax.lax.stop_gradient(C.bellman_target(w, q_tot_next, model.gamma))
    loss = 0.5 * C.masked_mean((y - q_tot[:-1]) ** 2, mask)
    return loss, _team_metrics(loss, y, q_sel, mask, model.spec.num_agents)


def qplex_loss(model, params, target, tm):
    w, mask, q, q_t, q_sel, a_next, q_next = _agent_terms(model, params, target, tm)
    v = C.max_avail(q, w["avail"])
    q_tot = model.critic.apply(params["critic"], q_sel, v, w["state"], w["action"])
    v_next = C.max_avail(q_t, w["avail"])
    q_tot_next = model.critic.apply(target["critic"], q_next, v_next, w["state"], a_next)
    y = jax.lax.stop_gradient(C.bellman_target(w, q_tot_next, model.gamma))
    loss = 0.5 * C.masked_mean((y - q_tot[:-1]) ** 2, mask)
    return loss, _team_metrics(loss, y, q_sel, mask, model.spec.num_agents)


def build_qmix(spec, cfg):
    a = cfg.algo
    return QMixMixer(spec.num_agents, a.mixer_embed_dim, a.hypernet_hidden, a.mixer_init_scale)


def build_qplex(spec, cfg):
    a = cfg.algo
    return QPlexMixer(spec.num_agents, spec.num_actions, a.qplex_heads, a.qplex_embed_dim)


def init_qmix(mixer, key, spec):
    return mixer.init(key, jnp.zeros((1, spec.num_agents)), jnp.zeros((1, *spec.state_shape)))


def init_qplex(mixer, key, spec):
    n = spec.num_agents
    return mixer.init(key, jnp.zeros((1, n)), jnp.zeros((1, n)), jnp.zeros((1, *spec.state_shape)),
                      jnp.zeros((1, n), jnp.int32))
