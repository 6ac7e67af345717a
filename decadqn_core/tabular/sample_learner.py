"""Tabular, sample-based Dec-ADQN (and IQL): the algorithm without function approximation.

Tables instead of networks: U_t(τ, s, u) over joint AOHs, states and joint actions, and
Q_i,t(τ_i, u_i) over each agent's AOHs; the same losses as Eq. 3-4 (U regresses onto
y = r + γ U(τ', s', π̂(τ')) with π̂ the agents' greedy actions, every Q_i onto the same y),
a replay of recent episodes sampled uniformly, and ε-greedy acting with an ε floor. IQL's
tables are the Q_i alone, each regressing onto its own r + γ max Q_i(τ'_i, ·).

It sits between exact DAPI and the neural runs: what it does is the algorithm's, not a
function approximator's. Each cell's step size is 1/n^0.85 with n its visits so far (Robbins-
Monro; 0.85, measured on Dec-Tiger h2 against 0.7 and 1.0): the tables settle on the fixed
point of a policy that stops changing instead of jittering around it at a constant step's
noise floor. A run stops when it has converged:
ε at its floor, the greedy policy unchanged over the last `stable` snapshots and (Dec-ADQN)
the exact fixed-point residual (fixed_point.residual, under the ε-greedy behaviour the
updates sample) below `tol` of the problem's value scale on every cell the behaviour reaches
with probability >= fixed_point.MIN_WEIGHT; or at `max_episodes`, reported as not converged.
The max over every reached cell and the reach-weighted mean are reported beside it: cells
reached with probability ~ε^2 are sampled a handful of times in a run, so the plain max
measures coverage as much as convergence (measured: Dec-Tiger h3, U exact to 0.45 on
average with a max of 101 at a cell never sampled), while a weighted mean lets a rarely
taken action's Q be wrong by more than the action gap (measured: the climbing game then
"converged" on (2, 2), which is not PBP).
IQL has no exact fixed point to compare with: its measure is the tables' largest change
between two snapshots.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .dapi import certify, value_scale
from .evaluation import joint_value, resolve_discount
from .fixed_point import Residual, joint_sizes, residual
from .model import DecPOMDP
from .policy import JointPolicy
from .sampling import _categorical


@dataclass(frozen=True)
class TabularSettings:
    algo: str = "dec_adqn"  # or "iql"
    episodes_per_iter: int = 64
    updates_per_iter: int = 1024  # transitions drawn from the replay per iteration
    buffer_episodes: int = 4096
    eps_start: float = 1.0
    eps_floor: float = 0.1
    eps_decay_episodes: int = 20_000
    lr_power: float = 0.85  # a cell's step is 1/n^lr_power
    snapshot_every: int = 20  # iterations
    stable: int = 5  # snapshots with one greedy policy
    tol: float = 0.01  # of the problem's value scale (dapi.value_scale)
    max_episodes: int = 2_000_000
    seed: int = 0


@dataclass
class Snapshot:
    episodes: int
    env_steps: int
    updates: int
    eps: float
    value: float
    residual: float | None  # Dec-ADQN: the residual's max over common cells; IQL: the tables' max change
    changed: bool  # the greedy policy differs from the previous snapshot's
    residual_max: float | None = None  # Dec-ADQN: the max over every reached cell
    residual_mean: float | None = None  # Dec-ADQN: reach-weighted mean


@dataclass
class TabularRun:
    settings: TabularSettings
    converged: bool
    policy: JointPolicy
    value: float
    pbp: bool
    gains: tuple[float, ...]  # each agent's best-response gain (the PBP certificate)
    episodes: int
    env_steps: int
    updates: int
    residual: Residual | None
    snapshots: list[Snapshot] = field(default_factory=list)


class TabularLearner:
    def __init__(self, model: DecPOMDP, horizon: int, settings: TabularSettings = TabularSettings(),
                 discount: float | None = None):
        if settings.algo not in ("dec_adqn", "iql"):
            raise ValueError(f"algo: {settings.algo!r} is not one of ['dec_adqn', 'iql']")
        self.model, self.horizon, self.s = model, horizon, settings
        self.gamma = resolve_discount(model, discount)
        self.rng = np.random.default_rng(settings.seed)
        n = model.n_agents
        self.q = [[np.zeros(((a * o) ** t, a)) for t in range(horizon)]
                  for a, o in zip(model.n_actions, model.n_observations)]
        self.q_n = [[np.zeros_like(x) for x in per] for per in self.q]
        self.u = [np.zeros(joint_sizes(model, t) + (model.n_states, model.n_joint_actions)) for t in range(horizon)]
        self.u_n = [np.zeros_like(x) for x in self.u]
        self.buffer: list[dict] = []
        self.episodes = self.updates = 0
        self._strides = np.asarray(model.action_strides)
        self._n = n

    # -- acting ------------------------------------------------------------------------------
    def greedy_policy(self) -> JointPolicy:
        tables = tuple(tuple(q.argmax(axis=1) for q in per) for per in self.q)
        return JointPolicy(self.model.n_actions, self.model.n_observations, tables)

    def eps(self) -> float:
        frac = min(1.0, self.episodes / max(1, self.s.eps_decay_episodes))
        return self.s.eps_start + frac * (self.s.eps_floor - self.s.eps_start)

    def play(self, episodes: int, eps: float) -> dict:
        """Episodes under ε-greedy π̂; per step arrays [T, E] (AOH indices [T+1, n, E])."""
        m, rng, n, horizon = self.model, self.rng, self._n, self.horizon
        state = _categorical(rng, np.broadcast_to(m.initial, (episodes, m.n_states)))
        hist = np.zeros((horizon + 1, n, episodes), dtype=np.int64)
        states = np.zeros((horizon + 1, episodes), dtype=np.int64)
        acts = np.zeros((horizon, n, episodes), dtype=np.int64)
        rewards = np.zeros((horizon, episodes))
        states[0] = state
        for t in range(horizon):
            for j in range(n):
                greedy = self.q[j][t][hist[t, j]].argmax(axis=1)
                explore = rng.random(episodes) < eps
                acts[t, j] = np.where(explore, rng.integers(m.n_actions[j], size=episodes), greedy)
            joint = (self._strides[:, None] * acts[t]).sum(0)
            nxt = _categorical(rng, m.transitions[joint, state])
            jo = _categorical(rng, m.observations[joint, nxt])
            rewards[t] = m.rewards[joint, state, nxt, jo]
            obs = np.unravel_index(jo, m.n_observations)
            for j in range(n):
                a, o = m.n_actions[j], m.n_observations[j]
                hist[t + 1, j] = hist[t, j] * (a * o) + acts[t, j] * o + obs[j]
            state = nxt
            states[t + 1] = state
        self.episodes += episodes
        return {"hist": hist, "states": states, "acts": acts, "rewards": rewards}

    # -- learning ----------------------------------------------------------------------------
    def _step(self, table, counts, index, target):
        """Move each indexed cell toward the mean of its targets by 1/n^p (n: its visits)."""
        flat, n_flat = table.reshape(-1), counts.reshape(-1)
        cell = np.ravel_multi_index(index, table.shape)
        uniq, inv = np.unique(cell, return_inverse=True)
        err = np.bincount(inv, weights=target - flat[cell], minlength=len(uniq))
        hits = np.bincount(inv, minlength=len(uniq)).astype(float)
        n_flat[uniq] += hits
        flat[uniq] += (err / hits) * np.minimum(1.0, hits / n_flat[uniq] ** self.s.lr_power)

    def learn(self, batch: int) -> None:
        n, horizon = self._n, self.horizon
        ep = self.rng.integers(len(self.buffer), size=batch)
        t = self.rng.integers(horizon, size=batch)
        for d in range(horizon):
            sel = t == d
            if not sel.any():
                continue
            eps = [self.buffer[k] for k in ep[sel]]
            hist = np.stack([e["hist"][d] for e in eps], -1)  # (n, B)
            nxt = np.stack([e["hist"][d + 1] for e in eps], -1)
            s = np.array([e["states"][d] for e in eps])
            s2 = np.array([e["states"][d + 1] for e in eps])
            acts = np.stack([e["acts"][d] for e in eps], -1)
            r = np.array([e["rewards"][d] for e in eps])
            joint = (self._strides[:, None] * acts).sum(0)
            last = d + 1 == horizon
            if self.s.algo == "iql":
                for i in range(n):
                    boot = 0.0 if last else self.q[i][d + 1][nxt[i]].max(axis=1)
                    self._step(self.q[i][d], self.q_n[i][d], (hist[i], acts[i]), r + self.gamma * boot)
                continue
            if last:
                y = r
            else:
                greedy = np.stack([self.q[j][d + 1][nxt[j]].argmax(axis=1) for j in range(n)])
                g_joint = (self._strides[:, None] * greedy).sum(0)
                y = r + self.gamma * self.u[d + 1][tuple(nxt) + (s2, g_joint)]
            self._step(self.u[d], self.u_n[d], tuple(hist) + (s, joint), y)
            for i in range(n):
                self._step(self.q[i][d], self.q_n[i][d], (hist[i], acts[i]), y)
        self.updates += batch

    def _add(self, played: dict) -> None:
        E = played["rewards"].shape[1]
        for k in range(E):
            self.buffer.append({"hist": played["hist"][:, :, k], "states": played["states"][:, k],
                                "acts": played["acts"][:, :, k], "rewards": played["rewards"][:, k]})
        if len(self.buffer) > self.s.buffer_episodes:
            del self.buffer[: len(self.buffer) - self.s.buffer_episodes]

    # -- the run -----------------------------------------------------------------------------
    def run(self) -> TabularRun:
        s, m = self.s, self.model
        tol = s.tol * value_scale(m, self.horizon, self.gamma)
        snaps: list[Snapshot] = []
        policies: list[JointPolicy] = []
        last_q = None
        it = 0
        converged = False
        res = None
        while self.episodes < s.max_episodes:
            self._add(self.play(s.episodes_per_iter, self.eps()))
            self.learn(s.updates_per_iter)
            it += 1
            if it % s.snapshot_every:
                continue
            pi = self.greedy_policy()
            changed = bool(policies) and any(pi.differs_from(policies[-1], i) for i in range(m.n_agents))
            policies.append(pi)
            eps = self.eps()
            if s.algo == "dec_adqn":
                res = residual(m, pi, self.u, self.q, eps, self.gamma)
                measure, worst, mean = res.common, res.max, max(res.u_mean, res.q_mean)
            else:
                flat = np.concatenate([x.ravel() for per in self.q for x in per])
                measure = float(np.abs(flat - last_q).max()) if last_q is not None else float("inf")
                worst, mean, last_q = None, None, flat
            snaps.append(Snapshot(self.episodes, self.episodes * self.horizon, self.updates, eps,
                                  joint_value(m, pi, self.gamma), measure, changed, worst, mean))
            recent = snaps[-s.stable:]
            if (eps <= s.eps_floor + 1e-12 and len(recent) == s.stable and not any(x.changed for x in recent[1:])
                    and measure <= tol):
                converged = True
                break
        pi = self.greedy_policy()
        cert = certify(m, pi, self.gamma)
        return TabularRun(s, converged, pi, cert.value, cert.certified, cert.gaps, self.episodes,
                          self.episodes * self.horizon, self.updates, res, snaps)
