"""Cutting rollouts into the stored sequences of the contract, and an in-memory ring buffer.

Every sequence starts with the last `burn_in + 1` records of the previous rollout of the same
env, then that env's K new records: T = burn_in + 1 + K. The extra record is the successor of
the previous rollout's last step, so each transition carries a loss in exactly one sequence,
and the burn-in records rebuild the recurrent state from the stored one. Before an env's
first rollout the overlap is padding (valid=False).

With `reset_every_rollout` (episode-aligned, as JaxMARL) nothing is carried over: every env
starts a new episode at every rollout, so a sequence is that rollout's K records, T = K, and
starts at an episode's first step; the last step only serves as a successor.
"""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from decadqn_core.envs.base import EnvSpec
from decadqn_core.rollout import RECORD_FIELDS

SEQUENCE_FIELDS = ("obs", "state", "action", "avail", "reward", "terminated", "truncated", "first", "valid",
                   "h0_agents", "h0_critic", "param_version")


def carried(burn_in: int, aligned: bool = False) -> int:
    """Records a sequence takes from the previous rollout of its env."""
    return 0 if aligned else burn_in + 1


def sequence_length(num_steps: int, burn_in: int, aligned: bool = False) -> int:
    return num_steps + carried(burn_in, aligned)


def record_templates(spec: EnvSpec, hidden: int) -> dict:
    """Shape and dtype of one env's record at one step (what `rollout` emits per env)."""
    N, A = spec.num_agents, spec.num_actions
    return {
        "obs": ((N, *spec.obs_shape), spec.obs_dtype), "state": (tuple(spec.state_shape), spec.state_dtype),
        "avail": ((N, A), jnp.bool_), "first": ((), jnp.bool_), "action": ((N,), jnp.int32),
        "reward": ((), jnp.float32), "terminated": ((), jnp.bool_), "truncated": ((), jnp.bool_),
        "valid": ((), jnp.bool_), "h": ((N, hidden), jnp.float32),
    }


def sequence_spec(spec: EnvSpec, hidden: int, critic_hidden: int, num_steps: int, burn_in: int,
                  aligned: bool = False) -> dict:
    """name -> (shape, dtype) of one stored sequence: the table spec replay is created with."""
    T = sequence_length(num_steps, burn_in, aligned)
    rec = record_templates(spec, hidden)
    out = {k: ((T, *shape), dt) for k, (shape, dt) in rec.items() if k != "h"}
    out["h0_agents"] = rec["h"]
    out["h0_critic"] = ((critic_hidden,), jnp.float32)
    # int32 whatever jax_enable_x64 says: cut() writes int32, and a table made from
    # services/replay/spec.py (`decadqn replay --spec overcooked-paper`) holds int32.
    out["param_version"] = ((), jnp.int32)
    return {k: out[k] for k in SEQUENCE_FIELDS}


def init_tail(spec: EnvSpec, hidden: int, num_envs: int, burn_in: int, aligned: bool = False) -> dict:
    L = carried(burn_in, aligned)
    return {k: jnp.zeros((L, num_envs, *shape), dt) for k, (shape, dt) in record_templates(spec, hidden).items()}


def cut(tail: dict, records: dict, critic_hidden: int, param_version) -> tuple[dict, dict]:
    """tail [L, E, ...] + records [K, E, ...] -> (sequences [E, T, ...], new tail)."""
    L = tail["valid"].shape[0]
    full = {k: jnp.concatenate([tail[k], records[k]], 0) for k in RECORD_FIELDS}
    E = full["valid"].shape[1]
    seqs = {k: jnp.swapaxes(full[k], 0, 1) for k in RECORD_FIELDS if k != "h"}
    seqs["h0_agents"] = full["h"][0]
    # Actors have no U, so the critic's recurrent state starts from zero and burn-in warms it.
    seqs["h0_critic"] = jnp.zeros((E, critic_hidden), jnp.float32)
    seqs["param_version"] = jnp.full((E,), param_version, jnp.int32)
    new_tail = {k: full[k][full[k].shape[0] - L:] for k in RECORD_FIELDS}
    return {k: seqs[k] for k in SEQUENCE_FIELDS}, new_tail


@flax.struct.dataclass
class SequenceBuffer:
    data: dict  # name -> [capacity, ...]
    ptr: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return self.data["valid"].shape[0]


def buffer_init(seq_spec: dict, capacity: int) -> SequenceBuffer:
    data = {k: jnp.zeros((capacity, *shape), dt) for k, (shape, dt) in seq_spec.items()}
    return SequenceBuffer(data, jnp.int32(0), jnp.int32(0))


def buffer_add(buf: SequenceBuffer, seqs: dict) -> SequenceBuffer:
    n = seqs["valid"].shape[0]
    idx = (buf.ptr + jnp.arange(n)) % buf.capacity
    data = {k: buf.data[k].at[idx].set(seqs[k].astype(buf.data[k].dtype)) for k in buf.data}
    return SequenceBuffer(data, (buf.ptr + n) % buf.capacity, jnp.minimum(buf.size + n, buf.capacity))


def buffer_sample(buf: SequenceBuffer, key, batch_size: int) -> dict:
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buf.size, 1))
    return {k: v[idx] for k, v in buf.data.items()}
