"""Array mechanics shared by every exact pass over histories.

A depth-t layer is an array over (D_1, ..., D_n, S): one axis per agent's histories and one
for the state. For the joint evaluation every agent's axis holds observation histories (its
actions follow from them). For agent i's own decision problem ("free" agent i) its axis holds
all its AOHs instead, and a leading axis of size A_i says which action it takes now, while
the others keep following their policies. The child of (history k, action a, observation o)
is laid out as described in policy.py, so moving one layer forward or backward is one gather,
one batched matmul and a transpose.
"""
from __future__ import annotations

import numpy as np

from .model import DecPOMDP


def joint_action_grid(model: DecPOMDP, actions, free: int | None = None) -> np.ndarray:
    """Flat joint action for every combination of histories; shape (D_1', ..., D_n'), with a
    leading A_free axis and D_free' = 1 when an agent is free. actions[j]: (D_j,) int array
    (ignored for the free agent)."""
    n = model.n_agents
    strides = model.action_strides
    grid = np.zeros((1,) * n, dtype=np.int64)
    for j in range(n):
        if j == free:
            continue
        shape = [1] * n
        shape[j] = -1
        grid = grid + strides[j] * np.asarray(actions[j]).reshape(shape)
    if free is not None:
        own = strides[free] * np.arange(model.n_actions[free]).reshape((-1,) + (1,) * n)
        grid = own + grid[None]
    return grid


def _flat_dynamics(model: DecPOMDP) -> np.ndarray:
    n_s = model.n_states
    return model.dynamics.reshape(model.n_joint_actions, n_s, n_s * model.n_joint_observations)


def propagate(model: DecPOMDP, reach: np.ndarray, grid: np.ndarray, free: int | None = None) -> np.ndarray:
    """Forward pass, one layer: P(histories at t+1, s') from P(histories at t, s)."""
    n, n_s = model.n_agents, model.n_states
    lead = 0 if free is None else 1
    step = _flat_dynamics(model)[grid]  # grid.shape + (S, S' * JO)
    out = np.matmul(reach[(None,) * lead + (Ellipsis, None, slice(None))], step)[..., 0, :]
    out = out.reshape(out.shape[:-1] + (n_s,) + model.n_observations)
    # axes now: [A_free], D_1..D_n, S', O_1..O_n  ->  D_1 [A_free] O_1, ..., D_n O_n, S'
    order = []
    for j in range(n):
        order.append(lead + j)
        if j == free:
            order.append(0)
        order.append(lead + n + 1 + j)
    order.append(lead + n)
    out = out.transpose(order)
    return out.reshape(child_sizes(model, reach.shape[:-1], free) + (n_s,))


def expect_next(model: DecPOMDP, values_next: np.ndarray, grid: np.ndarray, sizes: tuple[int, ...],
                free: int | None = None) -> np.ndarray:
    """Backward pass, one layer: E[V_{t+1}(children, s') | histories at t, s, actions in grid].
    values_next: (D^{t+1}_1, ..., D^{t+1}_n, S'); sizes: (D_1, ..., D_n) at depth t.
    Returns ([A_free], D_1, ..., D_n, S)."""
    n, n_s = model.n_agents, model.n_states
    lead = 0 if free is None else 1
    split = []
    for j in range(n):
        split += [sizes[j]] + ([model.n_actions[j]] if j == free else []) + [model.n_observations[j]]
    v = values_next.reshape(split + [n_s])
    # axes of v: per agent (D_j, [A_j], O_j) then S'; want [A_free], D_1..D_n, S', O_1..O_n
    pos, d_axes, o_axes, a_axis = 0, [], [], []
    for j in range(n):
        d_axes.append(pos)
        pos += 1
        if j == free:
            a_axis.append(pos)
            pos += 1
        o_axes.append(pos)
        pos += 1
    v = v.transpose(a_axis + d_axes + [pos] + o_axes)
    v = v.reshape(v.shape[: lead + n] + (-1, 1))
    step = _flat_dynamics(model)[grid]
    return np.matmul(step, v)[..., 0]


def child_sizes(model: DecPOMDP, sizes, free: int | None = None) -> tuple[int, ...]:
    return tuple(int(d) * (model.n_actions[j] if j == free else 1) * model.n_observations[j]
                 for j, d in enumerate(sizes))
