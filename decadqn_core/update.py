"""The one update step every mode trains with: `update(train_state, batch, key)`.

The fused trainer calls it inside its jitted loop; the distributed learner calls the same
function on batches from replay. One call is one gradient step on one batch of sequences
([B, T, ...], the contract in docs/design.md); target networks follow every
`target_update_interval * num_epochs` gradient steps, i.e. every `target_update_interval`
rollouts of the fused trainer, whichever mode counts them.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from decadqn_core import algos
from decadqn_core.algos.common import Model, loss_view, time_major
from decadqn_core.config import Config
from decadqn_core.envs.base import EnvSpec
from decadqn_core.networks.agent import AgentNetwork, AgentQ
from decadqn_core.optim import make_optimizer


@flax.struct.dataclass
class TrainState:
    params: dict  # {"agent": ..., "critic": ...}
    target: dict
    opt_state: Any
    grad_steps: jax.Array  # int32


@dataclasses.dataclass(frozen=True)
class Learner:
    """The networks, the loss and the optimizer of one run: what `init` and `update` close over."""

    model: Model
    algorithm: algos.Algorithm
    optimizer: optax.GradientTransformation
    # algo.authors_optimizer: one optimizer state, applied to U's gradient (the agents'
    # zeroed), then to the agents' (U's zeroed), as adqn_rnn322.py's two apply_gradients.
    two_pass: bool = False

    def init(self, key) -> TrainState:
        # One program: run eagerly, every initialiser and optimizer slot is an op of its own,
        # each compiled for its shape (hundreds of compiles for one run).
        return self._init_program(key)

    @functools.cached_property
    def _init_program(self):
        return jax.jit(self._init)

    def _init(self, key) -> TrainState:
        k_agent, k_critic = jax.random.split(key)
        spec = self.model.spec
        params = {"agent": self.model.agent.init(k_agent, spec.obs_shape), "critic": {}}
        if self.model.critic is not None:
            params["critic"] = self.algorithm.init_critic(self.model.critic, k_critic, spec)
        return TrainState(
            params=params,
            target=jax.tree_util.tree_map(jnp.copy, params),
            opt_state=self.optimizer.init(params),
            grad_steps=jnp.int32(0),
        )

    def update(self, state: TrainState, batch: dict, key) -> tuple[TrainState, dict]:
        del key  # no stochastic part yet; kept so that every mode passes one
        tm = loss_view(self.model.cfg, time_major(batch))
        loss_fn = lambda p: self.algorithm.loss(self.model, p, state.target, tm)
        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        if self.two_pass:
            zeros = lambda tree: jax.tree_util.tree_map(jnp.zeros_like, tree)
            params, opt_state = state.params, state.opt_state
            for part in ({"agent": zeros(grads["agent"]), "critic": grads["critic"]},
                         {"agent": grads["agent"], "critic": zeros(grads["critic"])}):
                updates, opt_state = self.optimizer.update(part, opt_state, params)
                params = optax.apply_updates(params, updates)
        else:
            updates, opt_state = self.optimizer.update(grads, state.opt_state, state.params)
            params = optax.apply_updates(state.params, updates)
        grad_steps = state.grad_steps + 1
        t = self.model.cfg.train
        sync = (grad_steps % (t.target_update_interval * t.num_epochs)) == 0
        tau = t.tau
        target = jax.tree_util.tree_map(
            lambda tp, p: jnp.where(sync, tau * p + (1.0 - tau) * tp, tp), state.target, params
        )
        metrics = dict(metrics, loss=loss, grad_norm=optax.global_norm(grads))
        return TrainState(params, target, opt_state, grad_steps), metrics


def build(cfg: Config, spec: EnvSpec) -> Learner:
    algorithm = algos.get(cfg.algo.name)
    n = cfg.network
    agent = AgentNetwork(
        AgentQ(spec.obs_kind, n.hidden, n.conv_channels, spec.num_actions, n.gru_products),
        spec.num_agents, shared=n.share_agent_params, agent_id=n.agent_id,
    )
    critic = algorithm.build_critic(spec, cfg) if algorithm.build_critic else None
    model = Model(agent=agent, critic=critic, cfg=cfg, spec=spec)
    two_pass = algorithm.separate_optimizers and cfg.algo.authors_optimizer
    separate = algorithm.separate_optimizers and not cfg.algo.joint_optimizer and not two_pass
    own_mixer = critic is not None and not algorithm.separate_optimizers and cfg.algo.mixer_optimizer == "own"
    optimizer = make_optimizer(cfg, separate or own_mixer, n.share_agent_params, per_agent_clip=not own_mixer)
    return Learner(model, algorithm, optimizer, two_pass)


def critic_hidden_size(learner: Learner) -> int:
    """H_U of the contract's h0_critic; a 1-wide placeholder for algorithms without a recurrent critic."""
    return getattr(learner.model.critic, "width", 1)
