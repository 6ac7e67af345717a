"""The fused trainer: rollouts, the sequence buffer and the updates in one jitted program.

Each iteration rolls K steps in E envs, cuts E sequences into an on-device ring buffer and,
once learning has started, runs `num_epochs` calls of the shared `update` on uniformly
sampled batches. Several iterations run per host call; the host only logs, evaluates and
draws the progress bar.
"""
from __future__ import annotations

from collections.abc import Callable
import time

import flax.struct
import jax
import jax.numpy as jnp

from decadqn_core import sequences as S
from decadqn_core.acting import epsilon
from decadqn_core.config import Config
from decadqn_core.curves import RunDir, train_row
from decadqn_core.envs import make_env
from decadqn_core.optim import num_updates
from decadqn_core.rollout import Carry, episode_summary, init_carry, make_evaluate, make_rollout, make_test, random_keys
from decadqn_core.update import TrainState, build, critic_hidden_size


def eval_key(cfg: Config, env_step: int):
    """The key of the greedy test at env_step: the same in every mode, so equal parameters
    give equal test returns."""
    return jax.random.fold_in(jax.random.PRNGKey(cfg.train.seed + 7919), env_step)


def scans(cfg: Config, spec) -> bool:
    """Whether a run's updates go in one jitted scan (train.loop; see config.py): the fused
    trainer's chunks and the distributed learner's update groups make the same choice."""
    if cfg.train.loop != "auto":
        return cfg.train.loop == "scan"
    convolutional = "image" in (spec.obs_kind, spec.state_kind)
    return jax.default_backend() != "cpu" or not convolutional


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
        self.seq_spec = S.sequence_spec(self.spec, cfg.network.hidden, self.critic_hidden, t.num_steps, t.burn_in,
                                        t.reset_every_rollout)
        self.rollout = make_rollout(self.env, self.agent, cfg, t.num_steps)
        self.evaluate = jax.jit(make_test(self.env, self.agent, t.test_episodes, t.test_eps))
        # Compiled only when a run asks for the baseline (at its end).
        self.evaluate_random = jax.jit(make_evaluate(self.env, self.agent, t.test_episodes, eps=1.0))
        self.steps_per_iteration = t.num_envs * t.num_steps
        self.total_iterations = num_updates(cfg)
        # Compiled once per trainer and shared by every chunk size.
        self._collect_jit = jax.jit(self._collect, donate_argnums=0)
        self._learn_step_jit = jax.jit(self._learn_step, donate_argnums=0)
        self._chunks: dict = {}

    def init(self, key=None) -> FusedState:
        t = self.cfg.train
        key = jax.random.PRNGKey(t.seed) if key is None else key
        k_train, k_env, k_run = jax.random.split(key, 3)
        state = FusedState(
            train=self.learner.init(k_train),
            buffer=S.buffer_init(self.seq_spec, t.buffer_size),
            carry=init_carry(self.env, self.agent, k_env, t.num_envs),
            tail=S.init_tail(self.spec, self.cfg.network.hidden, t.num_envs, t.burn_in, t.reset_every_rollout),
            env_step=jnp.int32(0), iteration=jnp.int32(0), key=k_run,
        )
        # The chunk donates its input; leaves that share a buffer (e.g. constant observations
        # of a reset) cannot be donated twice, so every leaf gets its own copy.
        return jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), state)

    def _learn_step(self, train: TrainState, buffer, key):
        k_sample, k_update = jax.random.split(key)
        batch = S.buffer_sample(buffer, k_sample, self.cfg.train.batch_size)
        return self.learner.update(train, batch, k_update)

    def _learn(self, train: TrainState, buffer, key):
        train, metrics = jax.lax.scan(lambda ts, k: self._learn_step(ts, buffer, k), train,
                                      jax.random.split(key, self.cfg.train.num_epochs))
        return train, jax.tree_util.tree_map(lambda m: jnp.mean(m, 0), metrics)

    def _collect(self, state: FusedState):
        """One rollout and its sequences into the buffer: (state, episode stats, learning key)."""
        key, k_roll, k_learn = jax.random.split(state.key, 3)
        eps = epsilon(self.cfg, state.env_step)
        carry, records, stats = self.rollout(state.train.params["agent"], state.carry, state.env_step, eps, k_roll)
        seqs, tail = S.cut(state.tail, records, self.critic_hidden, state.train.grad_steps)
        buffer = S.buffer_add(state.buffer, seqs)
        new = state.replace(buffer=buffer, carry=carry, tail=tail, iteration=state.iteration + 1,
                            env_step=state.env_step + self.steps_per_iteration, key=key)
        return new, dict(episode_summary(stats), eps=eps), k_learn

    def iteration(self, state: FusedState) -> tuple[FusedState, dict]:
        """One rollout, then num_epochs updates once learning has started; all on device."""
        t = self.cfg.train
        state, stats, k_learn = self._collect(state)
        can_learn = (state.env_step >= t.learning_starts) & (state.buffer.size >= t.batch_size)
        shapes = jax.eval_shape(self._learn, state.train, state.buffer, k_learn)[1]
        skip = lambda tr, b, k: (tr, jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes))
        train, metrics = jax.lax.cond(can_learn, self._learn, skip, state.train, state.buffer, k_learn)
        return state.replace(train=train), dict(metrics, **stats, learned=can_learn.astype(jnp.float32))

    def learns_after(self, iteration: int) -> bool:
        """Whether iteration number `iteration` (0-based) updates: the host twin of `iteration`'s
        device condition."""
        t = self.cfg.train
        env_step = (iteration + 1) * self.steps_per_iteration
        size = min((iteration + 1) * t.num_envs, t.buffer_size)
        return env_step >= t.learning_starts and size >= t.batch_size

    def scans(self) -> bool:
        return scans(self.cfg, self.spec)

    def make_chunk(self, n: int):
        """A function running n iterations, their metrics stacked on a leading axis.

        As one lax.scan where `scans()`. Otherwise the host drives them: XLA's CPU backend
        runs convolution gradients nested in a loop or conditional about ten times slower than
        at top level (measured here: two updates 2.1 s inside lax.scan, 0.2 s outside), so there
        the rollout and each update are separate jitted calls, the same update the
        distributed learner calls. Without convolutions (SMAX, matrix games) the scan is
        faster on CPU too (SMAX 3m VDN: 3.4k against 2.8k env steps/s, docs/benchmarks.md).
        """
        if n in self._chunks:
            return self._chunks[n]
        if self.scans():
            self._chunks[n] = jax.jit(lambda s: jax.lax.scan(lambda x, _: self.iteration(x), s, None, length=n),
                                      donate_argnums=0)
            return self._chunks[n]
        collect, learn_step = self._collect_jit, self._learn_step_jit
        epochs = self.cfg.train.num_epochs
        zeros = None

        def chunk(state):
            nonlocal zeros
            rows = []
            for _ in range(n):
                learn = self.learns_after(int(state.iteration))
                state, stats, k_learn = collect(state)
                train, per_epoch = state.train, []
                if learn:
                    for k in jax.random.split(k_learn, epochs):
                        train, m = learn_step(train, state.buffer, k)
                        per_epoch.append(m)
                    metrics = jax.tree_util.tree_map(lambda *x: jnp.mean(jnp.stack(x), 0), *per_epoch)
                    if zeros is None:
                        zeros = jax.tree_util.tree_map(jnp.zeros_like, metrics)
                else:
                    if zeros is None:
                        shapes = jax.eval_shape(self._learn_step, train, state.buffer, k_learn)[1]
                        zeros = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
                    metrics = zeros
                state = state.replace(train=train)
                rows.append(dict(metrics, **stats, learned=jnp.float32(learn)))
            return state, jax.tree_util.tree_map(lambda *x: jnp.stack(x), *rows)

        self._chunks[n] = chunk
        return chunk

    def train(self, run: RunDir | None = None, progress: bool | None = None,
              on_row: Callable[[dict], None] | None = None) -> dict:
        """Run to total_timesteps; log a curve row every log_interval and test every test_interval.

        `on_row` sees every train and test row as it is written (the services export them as
        Prometheus metrics); the core itself stays free of any exporter.
        """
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
                if on_row is not None:
                    on_row(tests[-1])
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
            if on_row is not None:
                on_row(row)
            if bar is not None:
                bar.update(chunk_iters * self.steps_per_iteration)
                post = {"ret": row.get("train_return"), "upd": row["grad_steps"], "sps": int(row["env_steps_per_s"])}
                if tests:
                    post["test"] = round(tests[-1]["test_return"], 2)
                bar.set_postfix({k: v for k, v in post.items() if v is not None})
        if t.test_interval > 0:
            tests.append(self._test(state, run))
            if on_row is not None:
                on_row(tests[-1])
        if bar is not None:
            bar.close()
        elapsed = time.perf_counter() - t_start
        summary = {
            "env_steps": int(state.env_step), "grad_steps": int(state.train.grad_steps), "wall_s": elapsed,
            "env_steps_per_s": int(state.env_step) / elapsed,
            "final_test_return": tests[-1]["test_return"] if tests else None,
            "final_test_win_rate": tests[-1]["test_win_rate"] if tests else None,
        }
        if tests and "test_eps_return" in tests[-1]:
            summary.update(final_test_eps_return=tests[-1]["test_eps_return"], test_eps=t.test_eps)
        if t.test_interval > 0:
            summary.update(self.random_baseline(state))
        if run is not None:
            run.write_summary(summary)
        self.final_state = state
        return {"summary": summary, "rows": rows, "tests": tests}

    def _test(self, state: FusedState, run: RunDir | None) -> dict:
        k = eval_key(self.cfg, int(state.env_step))
        res = {k2: float(v) for k2, v in jax.device_get(self.evaluate(state.train.params["agent"], k)).items()}
        row = {"kind": "test", "env_steps": int(state.env_step), "grad_steps": int(state.train.grad_steps), **res}
        if run is not None:
            run.log(row)
        return row

    def random_baseline(self, state: FusedState) -> dict:
        """The uniformly random policy under the final test's protocol and key: what a
        learned test return is read against (random_test_return, random_test_win_rate, ...)."""
        res = jax.device_get(self.evaluate_random(state.train.params["agent"], eval_key(self.cfg, int(state.env_step))))
        return random_keys(res)

    def _row(self, m: dict, state: FusedState, steps: int, sps: float) -> dict:
        return train_row(m, steps, int(state.train.grad_steps), sps)
