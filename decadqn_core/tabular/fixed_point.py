"""The exact fixed point of Dec-ADQN's updates for a greedy joint policy π, and how far learned
tables are from it (Theorem 1's premise, measured exactly).

At a fixed point of Eq. 3-4 with π greedy in the Q_i:

* U = U^π at every (joint AOH τ, state s, joint action u) the data reach: U's TD target
  r + γ U(τ', s', π(τ')) bootstraps on π whatever the behaviour was;
* Q_i = the projection of U^π onto agent i's information under the distribution the updates
  sample: Q_i(τ_i, u_i) = E_b[U^π(τ, s, (u_i, u_-i)) | τ_i, u_i], (τ_-i, s, u_-i) drawn as the
  behaviour b reaches them. With the others exactly on π (ε = 0) that is Theorem 1's
  projection (projection.project); with ε-greedy others it is the projection the sampled
  updates actually converge to at the ε floor. `projection_gap` says how far apart the two are.

Joint AOHs index like the per-agent ones (policy.py): per depth t a dense axis per agent of
size (A_i O_i)^t, so U_t has shape (D_1, ..., D_n, S, JA). Small problems only (the point is
exactness): Dec-Tiger at horizon 4 is 216^2 x 2 x 9 cells at its last depth.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .evaluation import resolve_discount
from .model import DecPOMDP
from .policy import JointPolicy


def joint_sizes(model: DecPOMDP, t: int) -> tuple[int, ...]:
    return tuple((a * o) ** t for a, o in zip(model.n_actions, model.n_observations))


def _children(model: DecPOMDP, t: int, actions, observations) -> tuple[np.ndarray, ...]:
    """Per agent, the depth-(t+1) AOH index of each depth-t AOH after (action, observation)."""
    out = []
    for j, (a, o) in enumerate(zip(model.n_actions, model.n_observations)):
        d = (a * o) ** t
        out.append(np.arange(d) * (a * o) + actions[j] * o + observations[j])
    return tuple(out)


def _grid(arrays: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    n = len(arrays)
    return tuple(x.reshape((1,) * j + (-1,) + (1,) * (n - 1 - j)) for j, x in enumerate(arrays))


def policy_actions(model: DecPOMDP, policy: JointPolicy, t: int) -> np.ndarray:
    """π's joint action at every depth-t joint AOH: (D_1, ..., D_n) flat joint indices."""
    tables = [np.asarray(policy.tables[j][t]) for j in range(model.n_agents)]
    grids = _grid(tuple(tables))
    return sum(model.action_strides[j] * grids[j] for j in range(model.n_agents))


def exact_u(model: DecPOMDP, policy: JointPolicy, discount: float | None = None) -> list[np.ndarray]:
    """U^π_t(τ, s, u) at every joint AOH, per depth: (D_1, ..., D_n, S, JA)."""
    gamma = resolve_discount(model, discount)
    horizon = policy.horizon
    out: list[np.ndarray] = [None] * horizon
    v_next = None
    for t in reversed(range(horizon)):
        sizes = joint_sizes(model, t)
        u = np.broadcast_to(model.expected_rewards.T, sizes + model.expected_rewards.T.shape).copy()
        if v_next is not None:
            for ja in range(model.n_joint_actions):
                acts = model.action_components(ja)
                for jo in range(model.n_joint_observations):
                    obs = model.observation_components(jo)
                    child = v_next[_grid(_children(model, t, acts, obs))]  # (D_1..D_n, S')
                    # Σ_{s'} P(s', o | s, u) V(τ', s')
                    u[..., ja] += gamma * child @ model.dynamics[ja, :, :, jo].T
        out[t] = u
        pa = policy_actions(model, policy, t)
        v_next = np.take_along_axis(u, np.broadcast_to(pa[..., None, None], sizes + (model.n_states, 1)),
                                    axis=-1)[..., 0]
    return out


def behaviour_probs(model: DecPOMDP, policy: JointPolicy, t: int, eps: float, uniform: int | None = None):
    """Per agent j, (D_j, A_j): ε-greedy π_j at depth t (agent `uniform` plays uniformly)."""
    out = []
    for j in range(model.n_agents):
        a = model.n_actions[j]
        table = np.asarray(policy.tables[j][t])
        p = np.full((len(table), a), (1.0 if j == uniform else eps) / a)
        if j != uniform:
            p[np.arange(len(table)), table] += 1.0 - eps
        out.append(p)
    return out


def joint_action_probs(model: DecPOMDP, per_agent) -> np.ndarray:
    """(D_1, ..., D_n, JA): the product of the agents' action distributions."""
    n = model.n_agents
    out = np.ones(tuple(len(p) for p in per_agent) + (model.n_joint_actions,))
    for ja in range(model.n_joint_actions):
        acts = model.action_components(ja)
        grids = _grid(tuple(per_agent[j][:, acts[j]] for j in range(n)))
        prod = grids[0]
        for g in grids[1:]:
            prod = prod * g
        out[..., ja] = prod
    return out


def reach(model: DecPOMDP, policy: JointPolicy, eps: float, uniform: int | None = None) -> list[np.ndarray]:
    """P_b(τ, s) per depth, (D_1, ..., D_n, S), under the behaviour b: every agent ε-greedy in π
    (agent `uniform` uniform, so that all its AOHs get weight: its own choices do not change the
    posterior of the rest given its history)."""
    out = [model.initial.reshape((1,) * model.n_agents + (model.n_states,)).copy()]
    for t in range(policy.horizon - 1):
        probs = joint_action_probs(model, behaviour_probs(model, policy, t, eps, uniform))  # (D.., JA)
        nxt = np.zeros(joint_sizes(model, t + 1) + (model.n_states,))
        for ja in range(model.n_joint_actions):
            acts = model.action_components(ja)
            weighted = out[t] * probs[..., ja:ja + 1]  # (D.., S)
            for jo in range(model.n_joint_observations):
                obs = model.observation_components(jo)
                nxt[_grid(_children(model, t, acts, obs))] += weighted @ model.dynamics[ja, :, :, jo]
        out.append(nxt)
    return out


def exact_q(model: DecPOMDP, policy: JointPolicy, agent: int, eps: float, u_pi: list[np.ndarray] | None = None,
            discount: float | None = None) -> list[np.ndarray]:
    """Q_i per depth, (D_i, A_i): E_b[U^π(τ, s, (u_i, u_-i)) | τ_i, u_i] with the others
    ε-greedy in π (ε = 0: Theorem 1's projection). NaN where τ_i cannot occur."""
    u_pi = exact_u(model, policy, discount) if u_pi is None else u_pi
    n = model.n_agents
    out = []
    for t, (r, u) in enumerate(zip(reach(model, policy, eps, uniform=agent), u_pi)):
        per_agent = behaviour_probs(model, policy, t, eps, uniform=agent)
        q = np.zeros((r.shape[agent], model.n_actions[agent]))
        mass = r.sum(axis=tuple(k for k in range(n + 1) if k != agent))
        for ui in range(model.n_actions[agent]):
            others = [p if j != agent else np.eye(model.n_actions[agent])[[ui] * r.shape[agent]]
                      for j, p in enumerate(per_agent)]
            probs = joint_action_probs(model, others)  # u_i fixed, u_-i ~ b_-i
            expected = (u * probs[..., None, :]).sum(-1) * r  # (D.., S)
            q[:, ui] = expected.sum(axis=tuple(k for k in range(n + 1) if k != agent))
        with np.errstate(invalid="ignore", divide="ignore"):
            out.append(np.where(mass[:, None] > 0, q / mass[:, None], np.nan))
    return out


MIN_WEIGHT = 1e-3


@dataclass(frozen=True)
class Residual:
    """|learned - exact| over the cells the behaviour reaches: the max over all of them, the
    reach-weighted mean, and the max over the cells the behaviour reaches with probability at
    least `min_weight` (the "common" cells: a run samples them often; the rest, reached with
    probability ~ε^2, a handful of times). With every Q_i within δ of its exact value on the
    common cells, each greedy action there is within 2δ of the best one of the projection."""
    u_max: float
    u_mean: float
    q_max: float
    q_mean: float
    u_common: float = 0.0
    q_common: float = 0.0
    min_weight: float = MIN_WEIGHT

    @property
    def max(self) -> float:
        return max(self.u_max, self.q_max)

    @property
    def common(self) -> float:
        return max(self.u_common, self.q_common)


def residual(model: DecPOMDP, policy: JointPolicy, u_tables: list[np.ndarray], q_tables,
             eps: float, discount: float | None = None, min_weight: float = MIN_WEIGHT) -> Residual:
    """Learned U (per depth (D_1..D_n, S, JA)) and Q_i (q_tables[i][t]: (D_i, A_i)) against the
    exact fixed point for π under the ε-greedy behaviour (module docstring)."""
    u_pi = exact_u(model, policy, discount)
    joint = reach(model, policy, eps)
    u_err, u_w = [], []
    for t, (learned, exact, r) in enumerate(zip(u_tables, u_pi, joint)):
        probs = joint_action_probs(model, behaviour_probs(model, policy, t, eps))  # (D.., JA)
        w = r[..., None] * probs[..., None, :]  # (D.., S, JA)
        seen = w > 0
        u_err.append(np.abs(learned - exact)[seen])
        u_w.append(w[seen])
    q_err, q_w = [], []
    for i in range(model.n_agents):
        q_exact = exact_q(model, policy, i, eps, u_pi, discount)
        n = model.n_agents
        for t, (learned, exact, r) in enumerate(zip(q_tables[i], q_exact, joint)):
            mass = r.sum(axis=tuple(k for k in range(n + 1) if k != i))  # P_b(τ_i)
            own = behaviour_probs(model, policy, t, eps)[i]  # (D_i, A_i)
            w = mass[:, None] * own
            seen = (w > 0) & np.isfinite(exact)
            q_err.append(np.abs(learned - exact)[seen])
            q_w.append(w[seen])

    def stats(errs, ws):
        e, w = np.concatenate(errs), np.concatenate(ws)
        common = e[w >= min_weight]
        return ((float(e.max()) if e.size else 0.0), (float((e * w).sum() / w.sum()) if w.sum() > 0 else 0.0),
                (float(common.max()) if common.size else 0.0))

    u_max, u_mean, u_common = stats(u_err, u_w)
    q_max, q_mean, q_common = stats(q_err, q_w)
    return Residual(u_max, u_mean, q_max, q_mean, u_common, q_common, min_weight)


def projection_gap(model: DecPOMDP, policy: JointPolicy, eps: float, discount: float | None = None) -> float:
    """max |Q_i under ε-greedy others - Q_i under π_-i| over the AOHs both weigh: how far the
    fixed point the sampled updates reach at the ε floor is from Theorem 1's."""
    u_pi = exact_u(model, policy, discount)
    gap = 0.0
    for i in range(model.n_agents):
        a = exact_q(model, policy, i, eps, u_pi, discount)
        b = exact_q(model, policy, i, 0.0, u_pi, discount)
        for x, y in zip(a, b):
            both = np.isfinite(x) & np.isfinite(y)
            if both.any():
                gap = max(gap, float(np.abs(x - y)[both].max()))
    return gap


def greedy_gaps(model: DecPOMDP, policy: JointPolicy, eps: float, discount: float | None = None,
                min_weight: float = MIN_WEIGHT) -> tuple[float, ...]:
    """Per agent: the largest max_u Q_i(τ_i, u) - Q_i(τ_i, π_i(τ_i)) over the AOHs the ε-greedy
    behaviour reaches with probability >= min_weight, Q_i the exact projection under that
    behaviour. All 0: π is exactly the greedy policy of the fixed point the sampled updates
    converge to at that ε (the condition Theorem 1 starts from, with ε = 0 its own)."""
    u_pi = exact_u(model, policy, discount)
    joint = reach(model, policy, eps)
    n = model.n_agents
    out = []
    for i in range(n):
        worst = 0.0
        for t, (q, r) in enumerate(zip(exact_q(model, policy, i, eps, u_pi, discount), joint)):
            mass = r.sum(axis=tuple(k for k in range(n + 1) if k != i))
            seen = (mass >= min_weight) & np.isfinite(q).all(axis=1)
            if seen.any():
                own = q[np.arange(len(q)), np.asarray(policy.tables[i][t])]
                worst = max(worst, float((q.max(axis=1) - own)[seen].max()))
        out.append(worst)
    return tuple(out)


def observation_projection(model: DecPOMDP, policy: JointPolicy, agent: int, eps: float,
                           u_pi: list[np.ndarray] | None = None, discount: float | None = None):
    """Q_i over agent i's *observation* histories, per depth (O_i^t, A_i), and the behaviour's
    weight of each cell P_b(o_i) b_i(u_i | o_i): the fixed point of a Q_i that sees only its
    observations (the neural agents: their GRU is fed observations, not their own actions).
    Under a behaviour that acts on o_i alone (ε-greedy in an observation-history π), u_i is
    independent of the AOH given o_i, so E_b[U^π | o_i, u_i] is the AOH projection (exact_q)
    averaged over the AOHs with that observation part, weighted by P_b(τ_i). NaN where o_i
    cannot occur."""
    from .policy import observation_part

    n = model.n_agents
    a, o = model.n_actions[agent], model.n_observations[agent]
    q_aoh = exact_q(model, policy, agent, eps, u_pi, discount)
    joint = reach(model, policy, eps)
    obs_of = observation_part(a, o, policy.horizon)
    greedy = policy.observation_tables()[agent]
    q_out, w_out = [], []
    for t, (q, r) in enumerate(zip(q_aoh, joint)):
        mass = r.sum(axis=tuple(k for k in range(n + 1) if k != agent))  # P_b(τ_i), own actions ε-greedy
        m_obs = np.bincount(obs_of[t], weights=mass, minlength=o ** t)
        num = np.stack([np.bincount(obs_of[t], weights=mass * np.nan_to_num(q[:, u]), minlength=o ** t)
                        for u in range(a)], 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            q_out.append(np.where(m_obs[:, None] > 0, num / m_obs[:, None], np.nan))
        own = np.full((o ** t, a), eps / a)
        own[np.arange(o ** t), np.asarray(greedy[t])] += 1.0 - eps
        w_out.append(m_obs[:, None] * own)
    return q_out, w_out


def observation_residual(model: DecPOMDP, policy: JointPolicy, q_tables, eps: float,
                         discount: float | None = None, min_weight: float = MIN_WEIGHT,
                         projections=None) -> Residual:
    """Learned Q_i over observation histories (q_tables[i][t]: (O_i^t, A_i)) against
    observation_projection: max over the reached cells, reach-weighted mean, max over the
    common ones (weight >= min_weight). U is not read (u_* = 0): what Theorem 1's conclusion
    rests on is Q_i = Proj_i U^π, against the exact U^π, whatever the learned U is.
    `projections`: every agent's observation_projection, when the caller has them already."""
    if projections is None:
        u_pi = exact_u(model, policy, discount)
        projections = [observation_projection(model, policy, i, eps, u_pi, discount) for i in range(model.n_agents)]
    errs, ws = [], []
    for i, (exact, weight) in enumerate(projections):
        for learned, q, w in zip(q_tables[i], exact, weight):
            seen = (w > 0) & np.isfinite(q)
            errs.append(np.abs(np.asarray(learned, float) - q)[seen])
            ws.append(w[seen])
    e, w = np.concatenate(errs), np.concatenate(ws)
    common = e[w >= min_weight]
    return Residual(0.0, 0.0, float(e.max()) if e.size else 0.0,
                    float((e * w).sum() / w.sum()) if w.sum() > 0 else 0.0, 0.0,
                    float(common.max()) if common.size else 0.0, min_weight)


def observation_greedy_gaps(model: DecPOMDP, policy: JointPolicy, eps: float, discount: float | None = None,
                            min_weight: float = MIN_WEIGHT) -> tuple[float, ...]:
    """greedy_gaps for agents that act on observation histories: per agent, the largest
    max_u Q_i(o_i, u) - Q_i(o_i, π_i(o_i)) over the observation histories the behaviour
    reaches with probability >= min_weight, Q_i the observation projection under it. (The
    AOH gaps of greedy_gaps would also judge histories that differ only in the agent's own
    exploratory actions, which a policy on observations cannot tell apart.)"""
    u_pi = exact_u(model, policy, discount)
    out = []
    for i in range(model.n_agents):
        q, w = observation_projection(model, policy, i, eps, u_pi, discount)
        acts = policy.observation_tables()[i]
        worst = 0.0
        for t, (qt, wt) in enumerate(zip(q, w)):
            seen = (wt.sum(axis=1) >= min_weight) & np.isfinite(qt).all(axis=1)
            if seen.any():
                own = qt[np.arange(len(qt)), np.asarray(acts[t])]
                worst = max(worst, float((qt.max(axis=1) - own)[seen].max()))
        out.append(worst)
    return tuple(out)
