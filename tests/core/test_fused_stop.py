"""A fused run stops at total_timesteps: it ran whole log chunks, 48,000 env steps for a
40,000-step dpomdp preset, so ε reached its floor earlier than the schedule said. Its last,
shorter chunk runs in the program of the others, and computes what one scan would."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core import presets
from decadqn_core.fused import FusedTrainer


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_the_last_chunk_runs_only_what_is_left():
    # 128 env steps an iteration: 1000 steps are 7 iterations (896 steps); a row every 3.
    cfg = C.load(presets.resolve("configs/smoke/matrix_climb.yaml"),
                 ["train.total_timesteps=1000", "train.log_interval=384", "train.test_interval=0",
                  "train.learning_starts=128"])
    trainer = FusedTrainer(cfg)
    seen = []  # on_chunk: the state after each chunk, as a snapshot reader gets it
    out = trainer.train(progress=False, on_chunk=lambda state: seen.append(
        (int(state.env_step), int(state.train.grad_steps))))
    assert [r["env_steps"] for r in out["rows"]] == [384, 768, 896]
    assert seen == [(r["env_steps"], r["grad_steps"]) for r in out["rows"]]
    learning = sum(trainer.learns_after(i) for i in range(7))
    assert out["summary"]["env_steps"] == 896 and out["summary"]["grad_steps"] == learning * cfg.train.num_epochs
    # Chunks of 3, 3 and 1 iterations: one loop program, compiled once (a scan of length 1
    # was a second one).
    assert trainer.chunk_iters == 3 and trainer._loop_program(3)._cache_size() == 1
    assert sorted(trainer._chunks) == [1, 3] and list(trainer._loops) == [3]
    # Bit for bit the state that the 7 iterations make as one lax.scan.
    def seven(s):
        return jax.lax.scan(lambda x, _: trainer.iteration(x), s, None, length=7)[0]

    ref = jax.jit(seven)(trainer.init())
    got = trainer.resume_point()[0]
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ref), jax.tree_util.tree_leaves(got)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(path))
