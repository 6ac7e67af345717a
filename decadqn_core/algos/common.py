"""What every loss shares: the batch in time-major form, the TD mask, burn-in, masked means.

A batch is the sequence contract of docs/design.md stacked on a leading batch axis ([B, T, ...]).
Losses see it time-major ([T, B, ...]). The TD target at step t uses step t+1 of the same
sequence, so the last step of a sequence only ever serves as a successor.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from decadqn_core.config import Config
from decadqn_core.envs.base import EnvSpec
from decadqn_core.networks.agent import AgentNetwork

TIME_FIELDS = ("obs", "state", "action", "avail", "reward", "terminated", "truncated", "first", "valid",
               "agent_first")
NEG_INF = -1e9


@dataclasses.dataclass(frozen=True)
class Model:
    """Everything a loss needs that is not a parameter: networks, config, env spec."""

    agent: AgentNetwork
    critic: Any  # flax module or None
    cfg: Config
    spec: EnvSpec

    @property
    def burn_in(self) -> int:
        return self.cfg.train.burn_in

    @property
    def gamma(self) -> float:
        return self.cfg.train.gamma


# loss(model, params, target_params, batch_time_major) -> (scalar loss, metrics dict)
LossFn = Callable[[Model, dict, dict, dict], tuple[jax.Array, dict]]


def time_major(batch: dict) -> dict:
    return {k: (jnp.swapaxes(v, 0, 1) if k in TIME_FIELDS else v) for k, v in batch.items()}


def loss_view(cfg: Config, tm: dict) -> dict:
    """The time-major batch as the loss reads it under algo.recurrent_reset, algo.time_limit
    and algo.done_mask (config.py): "done" moves each GRU reset from an episode's first step
    to its last (a step's `first` becomes its own end of episode); "terminal" makes a time
    limit end the episode for the Bellman target; "previous_step" cuts step t's bootstrap
    where step t began an episode. The defaults return tm itself."""
    a = cfg.algo
    if a.recurrent_reset == "first" and a.time_limit == "masked" and a.done_mask == "own_step":
        return tm
    tm = dict(tm)
    tm_first = tm["first"]  # as stored, before a "done" reset moves it
    done = tm["terminated"] | tm["truncated"]
    if a.recurrent_reset == "done":
        tm["first"] = done
        # Each agent's own `dones` too: in SMAX an ally is done once dead (its only action
        # left is stop), and the authors' agents reset on that every step from its death on.
        # Generically: an agent with one available action at the next step of its episode.
        no_choice = jnp.sum(tm["avail"], -1) == 1  # [T, B, N]
        after = jnp.concatenate([no_choice[1:], no_choice[-1:]], 0)
        tm["agent_first"] = done[..., None] | after
    if a.time_limit == "terminal":
        tm["terminated"] = done
    if a.done_mask == "previous_step":
        # The stored `first` of step t is the previous step's done; nothing else is masked.
        tm["terminated"] = tm_first
        tm["truncated"] = jnp.zeros_like(tm["truncated"])
    return tm


def window(tm: dict, burn_in: int) -> dict:
    """The part of the time fields after burn-in (the steps that carry a loss)."""
    return {k: (v[burn_in:] if k in TIME_FIELDS else v) for k, v in tm.items()}


def td_mask(w: dict) -> jax.Array:
    """[T'-1, B]: step t has a TD target iff t and t+1 are real steps and t did not end by
    truncation alone — after a time limit the successor in the sequence is the reset
    observation, so bootstrapping from it would cross the episode boundary."""
    valid = w["valid"]
    trunc_only = w["truncated"] & ~w["terminated"]
    return (valid[:-1] & valid[1:] & ~trunc_only[:-1]).astype(jnp.float32)


def masked_mean(x, mask):
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def agent_resets(tm: dict) -> jax.Array:
    """What resets the agents' GRUs: [T, B], or [T, B, N] per agent (loss_view's "done")."""
    return tm.get("agent_first", tm["first"])


def agent_q(model: Model, agent_params, tm: dict) -> jax.Array:
    """Q-values [T', B, N, A] over the post-burn-in window; burn-in steps only warm the carry."""
    b = model.burn_in
    h = tm["h0_agents"]
    resets = agent_resets(tm)
    if b > 0:
        h, _ = model.agent.apply(agent_params, h, tm["obs"][:b], resets[:b])
        h = jax.lax.stop_gradient(h)
    _, q = model.agent.apply(agent_params, h, tm["obs"][b:], resets[b:])
    return q


def take(q, action):
    """q [..., A], action [...] -> q at the action."""
    return jnp.take_along_axis(q, action[..., None].astype(jnp.int32), -1)[..., 0]


def greedy(q, avail):
    return jnp.argmax(jnp.where(avail, q, NEG_INF), -1).astype(jnp.int32)


def max_avail(q, avail):
    return jnp.max(jnp.where(avail, q, NEG_INF), -1)


def bellman_target(w: dict, next_value, gamma: float):
    """y_t = r_t + gamma (1 - terminated_t) V_{t+1}, for t in [0, T'-1)."""
    not_term = 1.0 - w["terminated"][:-1].astype(jnp.float32)
    return w["reward"][:-1] + gamma * not_term * next_value[1:]


def per_agent_metrics(y, q_sel, mask):
    """Mean squared residual of each Q_i against y: at the projection this is the empirical
    conditional variance of y given agent i's information."""
    res = (y[..., None] - q_sel[:-1]) ** 2
    m = mask[..., None]
    return jnp.sum(res * m, (0, 1)) / jnp.maximum(jnp.sum(mask), 1.0)
