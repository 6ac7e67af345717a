"""The fused trainer: rollouts, the sequence buffer and the updates in one jitted program.

Each iteration rolls K steps in E envs, cuts E sequences into an on-device ring buffer and,
once learning has started, runs `num_epochs` calls of the shared `update` on uniformly
sampled batches. Several iterations run per host call; the host only logs, evaluates and
draws the progress bar.
"""
from __future__ import annotations

import time
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core import sequences as S
from decadqn_core.acting import epsilon
from decadqn_core.config import Config
from decadqn_core.curves import RunDir
from decadqn_core.envs import make_env
from decadqn_core.optim import num_updates
from decadqn_core.rollout import Carry, episode_summary, init_carry, make_evaluate, make_rollout
from decadqn_core.update import TrainState, build, critic_hidden_size


@flax.struct.dataclass
class FusedState:
    train: TrainState
    buffer: S.SequenceBuffer
    carry: Carry
    tail: dict
    env_step: jax.Array
    iteration: jax.Array
    key: jax.Array


class FusedTrainer:
    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.env = make_env(cfg.env)
        self.spec = self.env.spec
        self.learner = build(cfg, self.spec)
        self.agent = self.learner.model.agent
        t = cfg.train
        self.critic_hidden = critic_hidden_size(self.learner)
        self.seq_spec = S.sequence_spec(self.spec, cfg.network.hidden, self.critic_hidden, t.num_steps, t.burn_in)
        self.rollout = make_rollout(self.env, self.agent, cfg, t.num_steps)
        self.evaluate = jax.jit(make_evaluate(self.env, self.agent, t.test_episodes))
        self.steps_per_iteration = t.num_envs * t.num_steps
        self.total_iterations = num_updates(cfg)

    def init(self, key=None) -> FusedState:
        t = self.cfg.train
        key = jax.random.PRNGKey(t.seed) if key is None else key
        k_train, k_env, k_run = jax.random.split(key, 3)
        state = FusedState(
            train=self.learner.init(k_train),
            buffer=S.buffer_init(self.seq_spec, t.buffer_size),
            carry=init_carry(self.env, self.agent, k_env, t.num_envs),
            tail=S.init_tail(self.spec, self.cfg.network.hidden, t.num_envs, t.burn_in),
            env_step=jnp.int32(0), iteration=jnp.int32(0), key=k_run,
        )
        # The chunk donates its input; leaves that share a buffer (e.g. constant observations
        # of a reset) cannot be donated twice, so every leaf gets its own copy.
        return jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), state)

    def _learn(self, train: TrainState, buffer, key):
        t = self.cfg.train

        def epoch(ts, k):
            k_sample, k_update = jax.random.split(k)
            batch = S.buffer_sample(buffer, k_sample, t.batch_size)
            return self.learner.update(ts, batch, k_update)

        train, metrics = jax.lax.scan(epoch, train, jax.random.split(key, t.num_epochs))
        return train, jax.tree_util.tree_map(lambda m: jnp.mean(m, 0), metrics)

    def iteration(self, state: FusedState) -> tuple[FusedState, dict]:
        t = self.cfg.train
        key, k_roll, k_learn = jax.random.split(state.key, 3)
        eps = epsilon(self.cfg, state.env_step)
        agent_params = state.train.params["agent"]
        carry, records, stats = self.rollout(agent_params, state.carry, state.env_step, eps, k_roll)
        seqs, tail = S.cut(state.tail, records, self.critic_hidden, state.train.grad_steps)
        buffer = S.buffer_add(state.buffer, seqs)
        env_step = state.env_step + self.steps_per_iteration
        can_learn = (env_step >= t.learning_starts) & (buffer.size >= t.batch_size)
        metric_shapes = jax.eval_shape(self._learn, state.train, buffer, k_learn)[1]
        skip = lambda tr, b, k: (tr, jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shapes))
        train, metrics = jax.lax.cond(can_learn, self._learn, skip, state.train, buffer, k_learn)
        metrics = dict(metrics, **episode_summary(stats), learned=can_learn.astype(jnp.float32), eps=eps)
        new = FusedState(train, buffer, carry, tail, env_step, state.iteration + 1, key)
        return new, metrics

    def make_chunk(self, n: int):
        def chunk(state):
            return jax.lax.scan(lambda s, _: self.iteration(s), state, None, length=n)

        return jax.jit(chunk, donate_argnums=0)

    def train(self, run: RunDir | None = None, progress: bool | None = None, log=print) -> dict:
        """Run to total_timesteps; log a curve row every log_interval and test every test_interval."""
        cfg, t = self.cfg, self.cfg.train
        progress = cfg.run.progress_bar if progress is None else progress
        chunk_iters = max(1, min(t.log_interval // self.steps_per_iteration, self.total_iterations))
        chunk = self.make_chunk(chunk_iters)
        state = self.init()
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=self.total_iterations * self.steps_per_iteration, unit="step", unit_scale=True,
                       dynamic_ncols=True)
        rows, tests = [], []
        next_test = 0
        t_start = time.perf_counter()
        done_iters = 0
        last_row_time, last_row_steps = t_start, 0
        while done_iters < self.total_iterations:
            if t.test_interval > 0 and int(state.env_step) >= next_test:
                tests.append(self._test(state, run))
                next_test += t.test_interval
            state, metrics = chunk(state)
            done_iters += chunk_iters
            m = jax.device_get(metrics)
            now = time.perf_counter()
            steps = int(state.env_step)
            row = self._row(m, state, steps, (steps - last_row_steps) / max(now - last_row_time, 1e-9))
            last_row_time, last_row_steps = now, steps
            rows.append(row)
            if run is not None:
                run.log(row)
            if bar is not None:
                bar.update(chunk_iters * self.steps_per_iteration)
                post = {"ret": row.get("train_return"), "upd": row["grad_steps"], "sps": int(row["env_steps_per_s"])}
                if tests:
                    post["test"] = round(tests[-1]["test_return"], 2)
                bar.set_postfix({k: v for k, v in post.items() if v is not None})
        if t.test_interval > 0:
            tests.append(self._test(state, run))
        if bar is not None:
            bar.close()
        elapsed = time.perf_counter() - t_start
        summary = {
            "env_steps": int(state.env_step), "grad_steps": int(state.train.grad_steps), "wall_s": elapsed,
            "env_steps_per_s": int(state.env_step) / elapsed,
            "final_test_return": tests[-1]["test_return"] if tests else None,
            "final_test_win_rate": tests[-1]["test_win_rate"] if tests else None,
        }
        if run is not None:
            run.write_summary(summary)
        self.final_state = state
        return {"summary": summary, "rows": rows, "tests": tests}

    def _test(self, state: FusedState, run: RunDir | None) -> dict:
        k = jax.random.fold_in(jax.random.PRNGKey(self.cfg.train.seed + 7919), int(state.env_step))
        res = {k2: float(v) for k2, v in jax.device_get(self.evaluate(state.train.params["agent"], k)).items()}
        row = {"kind": "test", "env_steps": int(state.env_step), "grad_steps": int(state.train.grad_steps), **res}
        if run is not None:
            run.log(row)
        return row

    def _row(self, m: dict, state: FusedState, steps: int, sps: float) -> dict:
        episodes = float(np.sum(m["episodes"]))
        learned = m["learned"] > 0
        row: dict[str, Any] = {
            "kind": "train", "env_steps": steps, "grad_steps": int(state.train.grad_steps),
            "episodes": episodes, "eps": float(m["eps"][-1]), "env_steps_per_s": sps,
        }
        if episodes > 0:
            row["train_return"] = float(np.sum(m["return_sum"]) / episodes)
            row["train_shaped_return"] = float(np.sum(m["shaped_return_sum"]) / episodes)
            row["train_win_rate"] = float(np.sum(m["won_sum"]) / episodes)
        if learned.any():
            for key in ("loss", "loss_u", "q_mean", "target_mean", "grad_norm"):
                row[key] = float(np.mean(m[key][learned]))
            row["loss_q"] = np.mean(m["loss_q"][learned], 0).tolist()
            row["residual"] = np.mean(m["residual"][learned], 0).tolist()
        return row
