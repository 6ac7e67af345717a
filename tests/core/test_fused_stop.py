"""A fused run stops at total_timesteps: it ran whole log chunks, 48,000 env steps for a
40,000-step dpomdp preset, so ε reached its floor earlier than the schedule said."""
from __future__ import annotations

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
