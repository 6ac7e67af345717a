"""The fused trainer: rollouts, the sequence buffer and the updates in one jitted program.

Each iteration rolls K steps in E envs, cuts E sequences into an on-device ring buffer and,
once learning has started, runs `num_epochs` calls of the shared `update` on uniformly
sampled batches. Several iterations run per host call; the host only logs, evaluates and
draws the progress bar.

With `train.num_seeds` = S > 1 the whole state gains a leading seed axis and every step is
vmapped over it: S independent runs (seeds seed, seed+1, ...) in one program, each with the
keys, curves and tests it would have alone.
"""
from __future__ import annotations

import functools
import time

import flax.struct
import jax
import jax.numpy as jnp

from decadqn_core import sequences as S
from decadqn_core.acting import epsilon
from decadqn_core.budget import num_updates
from decadqn_core.config import Config
from decadqn_core.curves import train_row
from decadqn_core.envs import make_env
from decadqn_core.progress import bar as progress_bar
from decadqn_core.rollout import (
    Carry,
    episode_summary,
    final_test_summary,
    init_carry,
    make_rollout,
    make_tests,
    random_keys,
)
from decadqn_core.update import TrainState, build, critic_hidden_size
from decadqn_core.watchdog import Watchdog


def eval_key(cfg: Config, env_step: int, seed_index: int = 0):
    """The key of the greedy test at env_step: the same in every mode, so equal parameters
    give equal test returns; seed_index i is the run of seed train.seed + i."""
    return jax.random.fold_in(jax.random.PRNGKey(cfg.train.seed + seed_index + 7919), env_step)


def first_seed(x) -> int:
    """A counter of the fused state as an int: seed 0's (all vmapped seeds step alike)."""
    return int(jnp.ravel(x)[0])


def seed_config(cfg: Config, i: int) -> Config:
    """The config of seed i of a vmapped run, as the run it stands for: train.seed + i alone."""
    from decadqn_core.config import replace

    return replace(cfg, train={"seed": cfg.train.seed + i, "num_seeds": 1})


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
        self._stop_requested = False  # request_stop(): after the chunk in flight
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
        self.num_seeds = t.num_seeds
        self.evaluate, self.evaluate_random = make_tests(self.env, self.agent, t.test_episodes, t.test_eps,
                                                         self.num_seeds)
        self.steps_per_iteration = t.num_envs * t.num_steps
        self.total_iterations = num_updates(cfg)
        # Iterations per log chunk: the loop program's capacity (make_chunk).
        self.chunk_iters = max(1, min(t.log_interval // self.steps_per_iteration, self.total_iterations))
        # Compiled once per trainer and shared by every chunk size.
        self._collect_jit = jax.jit(self._per_seed(self._collect), donate_argnums=0)
        self._learn_step_jit = jax.jit(self._per_seed(self._learn_step), donate_argnums=0)
        self._epoch_keys = jax.jit(self._per_seed(lambda k: jax.random.split(k, t.num_epochs)))
        self._chunks: dict = {}  # n -> the function running n iterations (make_chunk)
        self._loops: dict = {}  # capacity -> the loop program the chunks of up to that many run in

    def _per_seed(self, f):
        """f over the seed axis of a vmapped run; f itself with one seed."""
        return jax.vmap(f) if self.num_seeds > 1 else f

    def _seed(self, tree, i: int):
        """Seed i's part of a (host) tree of the vmapped run."""
        return tree if self.num_seeds == 1 else jax.tree_util.tree_map(lambda x: x[i], tree)

    def init(self, key=None) -> FusedState:
        t = self.cfg.train
        if self.num_seeds > 1:
            # Seed i starts where a run of train.seed + i alone would.
            keys = jnp.stack([jax.random.PRNGKey(t.seed + i) for i in range(self.num_seeds)])
            return self._init_seeds(keys)
        # One program: eagerly, the buffer, carry and tail would be an op (and a compile) each.
        return self._init_one(jax.random.PRNGKey(t.seed) if key is None else key)

    @functools.cached_property
    def _init_one(self):
        return jax.jit(self._init)

    @functools.cached_property
    def _init_seeds(self):
        return jax.jit(jax.vmap(self._init))

    def _init(self, key) -> FusedState:
        t = self.cfg.train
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
        state, stats, k_learn = self._per_seed(self._collect)(state)
        # Every seed has stepped as far and filled as much: one condition for all, so that a
        # vmapped run does not compute the updates it would discard before learning starts.
        env_step, size = jnp.ravel(state.env_step)[0], jnp.ravel(state.buffer.size)[0]
        can_learn = (env_step >= t.learning_starts) & (size >= t.batch_size)
        learn = self._per_seed(self._learn)
        shapes = jax.eval_shape(learn, state.train, state.buffer, k_learn)[1]
        skip = lambda tr, b, k: (tr, jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes))
        train, metrics = jax.lax.cond(can_learn, learn, skip, state.train, state.buffer, k_learn)
        learned = jnp.broadcast_to(can_learn.astype(jnp.float32), jnp.shape(state.env_step))
        return state.replace(train=train), dict(metrics, **stats, learned=learned)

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

        As one program where `scans()`: a loop whose trip count is an argument, compiled once
        for up to `chunk_iters` iterations (n, if more), so that a run's last, shorter chunk
        runs in the program of the others. As a `lax.scan` of length n it was a program of its
        own, compiled again in every run whose total_timesteps is not a multiple of
        log_interval (SMAX 3m VDN, 2e5 env steps: 97 iterations, chunks of 10 and one of 7).
        Otherwise the host drives them: XLA's CPU backend runs convolution gradients nested
        in a loop or conditional about ten times slower than at top level (measured here: two
        updates 2.1 s inside lax.scan, 0.2 s outside), so there the rollout and each update
        are separate jitted calls, the same update the distributed learner calls. Without
        convolutions (SMAX, matrix games) the loop is faster on CPU too (SMAX 3m VDN: 3.4k
        against 2.8k env steps/s, docs/benchmarks.md).
        """
        if n in self._chunks:
            return self._chunks[n]
        if self.scans():
            capacity = max(n, self.chunk_iters)
            program, first_n = self._loop_program(capacity), self._first_rows(n, capacity)

            def chunk(state):
                state, metrics = program(state, jnp.int32(n))
                return state, first_n(metrics)

            chunk.lower = lambda state: program.lower(state, jnp.int32(n))  # as a jitted chunk's (benchmarks)
            self._chunks[n] = chunk
            return chunk
        collect, learn_step = self._collect_jit, self._learn_step_jit
        epochs = self.cfg.train.num_epochs
        zeros = None

        def chunk(state):
            nonlocal zeros
            rows = []
            for _ in range(n):
                learn = self.learns_after(first_seed(state.iteration))
                state, stats, k_learn = collect(state)
                train, per_epoch = state.train, []
                if learn:
                    keys = self._epoch_keys(k_learn)  # [epochs, 2], or [S, epochs, 2]
                    for e in range(epochs):
                        train, m = learn_step(train, state.buffer, keys[..., e, :])
                        per_epoch.append(m)
                    metrics = jax.tree_util.tree_map(lambda *x: jnp.mean(jnp.stack(x), 0), *per_epoch)
                    if zeros is None:
                        zeros = jax.tree_util.tree_map(jnp.zeros_like, metrics)
                else:
                    if zeros is None:
                        shapes = jax.eval_shape(self._per_seed(self._learn_step), train, state.buffer, k_learn)[1]
                        zeros = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
                    metrics = zeros
                state = state.replace(train=train)
                learned = jnp.full(jnp.shape(state.env_step), float(learn), jnp.float32)
                rows.append(dict(metrics, **stats, learned=learned))
            return state, jax.tree_util.tree_map(lambda *x: jnp.stack(x), *rows)

        self._chunks[n] = chunk
        return chunk

    def _loop_program(self, capacity: int):
        """(state, n) -> (state after n <= capacity iterations, metrics [capacity, ...] whose
        first n rows are theirs), the state donated; one per capacity."""
        if capacity not in self._loops:
            # Jitted so that the loop body reuses the trace that gave the rows' shapes: traced
            # twice, SMAX's iteration cost a second or more of Python per program.
            iteration = jax.jit(self.iteration)

            def run(state, n):
                shapes = jax.eval_shape(iteration, state)[1]
                rows = jax.tree_util.tree_map(lambda x: jnp.zeros((capacity, *x.shape), x.dtype), shapes)

                def body(i, carry):
                    state, rows = carry
                    state, m = iteration(state)
                    return state, jax.tree_util.tree_map(lambda r, x: r.at[i].set(x), rows, m)

                return jax.lax.fori_loop(0, n, body, (state, rows))

            self._loops[capacity] = jax.jit(run, donate_argnums=0)
        return self._loops[capacity]

    def _first_rows(self, n: int, capacity: int):
        if n == capacity:
            return lambda rows: rows
        return jax.jit(lambda rows: jax.tree_util.tree_map(lambda r: r[:n], rows))

    def train(self, run=None, progress: bool | None = None, on_row=None, on_chunk=None, on_stall=None,
              on_beat=None, resume=None):
        """Run to total_timesteps; log a curve row every log_interval and test every test_interval.

        `on_row` sees every train and test row as it is written (the services export them as
        Prometheus metrics); the core itself stays free of any exporter. `on_chunk(state)`
        sees the state after every log chunk (benchmarks/neural_vs_exact.py reads each
        snapshot's greedy policy, to tell a converged seed from a lucky last one). Returns
        {"summary", "rows", "tests"}. A vmapped run (train.num_seeds > 1) takes a list of
        run directories and of on_row callbacks, one per seed (None for none), and returns
        the list of each seed's result.

        A stall watchdog (train.watchdog_s) watches the loop: no chunk or test finished in that
        long, it writes every thread's stack to each run directory's stall.txt and to stderr,
        calls `on_stall(report)` and exits the process (decadqn_core/watchdog.py);
        `on_beat(unix_s)` sees every sign of progress.

        `resume`: (state, next_test) that an earlier session left (`resume_point`), to carry on
        where it stopped: the same iterations, keys and tests as an unbroken run.
        """
        runs = list(run) if isinstance(run, (list, tuple)) else [run]
        reports = [r.path / "stall.txt" for r in runs if r is not None and hasattr(r, "path")]
        watchdog = Watchdog(self.cfg.train.watchdog_s, f"fused run ({self.num_seeds} seed(s))", reports=reports,
                            on_stall=on_stall, on_beat=on_beat)
        with watchdog:
            return self._train(run, progress, on_row, on_chunk, watchdog.beat, resume)

    def request_stop(self) -> None:
        """Stop after the chunk in flight (Ctrl-C, SIGTERM): the state then is whole (a chunk
        donates its input, so a state caught mid-chunk is gone) and resume_point() has it."""
        self._stop_requested = True

    def resume_point(self) -> tuple | None:
        """(the state after the last finished chunk, the env step of the next test): what an
        interrupted run saves so that `train(resume=...)` continues it exactly."""
        if getattr(self, "_latest", None) is None:
            return None
        return self._latest, self._next_test

    def _train(self, run, progress, on_row, on_chunk, beat, resume=None):
        S_ = self.num_seeds
        runs = list(run) if isinstance(run, (list, tuple)) else [run]
        hooks = list(on_row) if isinstance(on_row, (list, tuple)) else [on_row]
        if len(runs) != S_ or len(hooks) != S_:
            raise ValueError(f"train.num_seeds={S_}: give one run directory and one on_row per seed "
                             f"(got {len(runs)} and {len(hooks)})")
        cfg, t = self.cfg, self.cfg.train
        progress = cfg.run.progress_bar if progress is None else progress
        beat("initialising (compiles the init program)")
        state, next_test = (self.init(), 0) if resume is None else resume
        self._latest, self._next_test = None, next_test
        beat("first chunk (compiles the training program)")
        bar = progress_bar(self.total_iterations * self.steps_per_iteration, progress)
        rows, tests = [[] for _ in range(S_)], [[] for _ in range(S_)]

        def emit(i, row, into):
            into[i].append(row)
            if runs[i] is not None:
                runs[i].log(row)
            if hooks[i] is not None:
                hooks[i](row)

        def test():
            for i, row in enumerate(self._test_rows(state)):
                emit(i, row, tests)
            beat(f"test at {self._env_step(state)} env steps")

        t_start = time.perf_counter()
        done_iters = int(first_seed(state.iteration))
        last_row_time, last_row_steps = t_start, self._env_step(state)
        start_steps = last_row_steps
        # Not reset here: a stop asked for while the init program compiled still holds.
        stopped = False
        while done_iters < self.total_iterations:
            if t.test_interval > 0 and self._env_step(state) >= next_test:
                test()
                next_test += t.test_interval
            # The last chunk runs only what is left, so the run stops at total_timesteps (whole
            # log chunks overshot it: 48,000 env steps for 40,000), in the same program.
            n = min(self.chunk_iters, self.total_iterations - done_iters)
            state, metrics = self.make_chunk(n)(state)
            done_iters += n
            m = jax.device_get(metrics)
            host = jax.device_get((state.env_step, state.train.grad_steps))
            beat(f"chunk {done_iters}/{self.total_iterations} iterations done")
            self._latest, self._next_test = state, next_test
            now = time.perf_counter()
            steps = self._env_step(state)
            sps = (steps - last_row_steps) / max(now - last_row_time, 1e-9)
            last_row_time, last_row_steps = now, steps
            for i in range(S_):
                m_i = m if S_ == 1 else jax.tree_util.tree_map(lambda x: x[:, i], m)  # noqa: B023
                env_i, grad_i = self._seed(host, i)
                emit(i, train_row(m_i, int(env_i), int(grad_i), sps), rows)
            if on_chunk is not None:
                on_chunk(state)
            if bar is not None:
                bar.update(n * self.steps_per_iteration)
                row = rows[0][-1]
                post = {"ret": row.get("train_return"), "upd": row["grad_steps"], "sps": int(row["env_steps_per_s"])}
                if tests[0]:
                    post["test"] = round(tests[0][-1]["test_return"], 2)
                bar.set_postfix({k: v for k, v in post.items() if v is not None})
            if self._stop_requested and done_iters < self.total_iterations:
                stopped = True
                break
        self._stop_requested = False  # answered; a trainer may train again
        if t.test_interval > 0 and not stopped:
            test()
        if bar is not None:
            bar.close()
        elapsed = time.perf_counter() - t_start
        baselines = self.random_baselines(state) if t.test_interval > 0 and not stopped else [{}] * S_
        host = jax.device_get((state.env_step, state.train.grad_steps))
        out = []
        for i in range(S_):
            env_i, grad_i = (int(x) for x in self._seed(host, i))
            last = tests[i][-1] if tests[i] else None
            summary = {
                "env_steps": env_i, "grad_steps": grad_i, "wall_s": elapsed,
                # Each seed's own rate; the program's is num_seeds times as many.
                "env_steps_per_s": (env_i - start_steps) / elapsed,
                **final_test_summary(last, baselines[i], t.test_eps),
                "interrupted": stopped, "completed": not stopped,
            }
            if S_ > 1:
                summary.update(num_seeds_vmapped=S_, seed_index=i)
            if runs[i] is not None:
                runs[i].write_summary(summary)
            out.append({"summary": summary, "rows": rows[i], "tests": tests[i]})
        self.final_state = state
        return out if S_ > 1 else out[0]

    def _env_step(self, state: FusedState) -> int:
        return first_seed(state.env_step)

    def _keys(self, env_step: int):
        """The test key of every seed at env_step (one key with one seed)."""
        if self.num_seeds == 1:
            return eval_key(self.cfg, env_step)
        return jnp.stack([eval_key(self.cfg, env_step, i) for i in range(self.num_seeds)])

    def _test_rows(self, state: FusedState) -> list[dict]:
        steps = self._env_step(state)
        res = jax.device_get(self.evaluate(state.train.params["agent"], self._keys(steps)))
        grads = jax.device_get(state.train.grad_steps)
        rows = []
        for i in range(self.num_seeds):
            r_i = self._seed(res, i)
            rows.append({"kind": "test", "env_steps": steps, "grad_steps": int(self._seed(grads, i)),
                         **{k: float(v) for k, v in r_i.items()}})
        return rows

    def random_baselines(self, state: FusedState) -> list[dict]:
        """The uniformly random policy under the final test's protocol and key, per seed: what a
        learned test return is read against (random_test_return, random_test_win_rate, ...)."""
        res = jax.device_get(self.evaluate_random(state.train.params["agent"], self._keys(self._env_step(state))))
        return [random_keys(self._seed(res, i)) for i in range(self.num_seeds)]

    def random_baseline(self, state: FusedState) -> dict:
        return self.random_baselines(state)[0]
