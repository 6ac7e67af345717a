"""Table 1's optimizer: gradient-norm clip, Adam or RAdam, optional linear LR decay.

Dec-ADQN gets one chain for U and one for the agents, and the agents' clip is per agent:
the Q_i regressions are independent problems, so one agent's large gradient must not
shrink another's step (the authors' code sums them under a single clip).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from decadqn_core.budget import total_grad_steps
from decadqn_core.config import Config


def learning_rate(cfg: Config):
    t = cfg.train
    if not t.lr_linear_decay:
        return t.lr
    # Decay counts optimizer steps; it reaches ~0 at the last planned gradient step.
    return optax.linear_schedule(t.lr, t.lr * 1e-6, total_grad_steps(cfg))


def _base(cfg: Config):
    t = cfg.train
    lr = learning_rate(cfg)
    if t.optimizer == "radam":
        return optax.radam(lr, eps=t.adam_eps)
    return optax.adam(lr, eps=t.adam_eps)


def clip_by_norm_per_agent(max_norm: float) -> optax.GradientTransformation:
    """Clip each agent's slice (leading axis of every leaf) to its own global norm."""

    def init_fn(params):
        return optax.EmptyState()

    def update_fn(updates, state, params=None):
        leaves = jax.tree_util.tree_leaves(updates)
        sq = sum(jnp.sum(x.reshape((x.shape[0], -1)) ** 2, axis=1) for x in leaves)
        scale = jnp.minimum(1.0, max_norm / (jnp.sqrt(sq) + 1e-12))
        updates = jax.tree_util.tree_map(lambda x: x * scale.reshape((-1,) + (1,) * (x.ndim - 1)), updates)
        return updates, state

    return optax.GradientTransformation(init_fn, update_fn)


def make_optimizer(cfg: Config, separate: bool, shared_agents: bool,
                   per_agent_clip: bool = True) -> optax.GradientTransformation:
    """separate: one chain for the agents and one for the critic or mixer (params' two
    keys); per_agent_clip: with independent agents, each agent's slice clipped on its own
    (Dec-ADQN's), else one clip over all agents (algo.mixer_optimizer: own, as the authors'
    QPLEX clips its agent network)."""
    clip = cfg.train.max_grad_norm
    if not separate:
        return optax.chain(optax.clip_by_global_norm(clip), _base(cfg))
    agent_clip = optax.clip_by_global_norm(clip) if shared_agents or not per_agent_clip \
        else clip_by_norm_per_agent(clip)
    return optax.multi_transform(
        {"agent": optax.chain(agent_clip, _base(cfg)),
         "critic": optax.chain(optax.clip_by_global_norm(clip), _base(cfg))},
        lambda params: {k: jax.tree_util.tree_map(lambda _: k, v) for k, v in params.items()},  # noqa: B023 - used at once
    )
