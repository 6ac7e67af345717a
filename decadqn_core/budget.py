"""What a config's budget buys: updates (one rollout of every environment each) and gradient
steps. Plain arithmetic without JAX, so that the processes that only plan or store (the replay
service, the run's registry) do not pay JAX's import (1.4 s on an idle 2-core machine, 5 s on
a busy one, and about 145 MiB each: benchmarks/replay_start.py)."""
from __future__ import annotations

from decadqn_core.config import Config


def num_updates(cfg: Config) -> int:
    t = cfg.train
    return max(1, t.total_timesteps // (t.num_envs * t.num_steps))


def total_grad_steps(cfg: Config) -> int:
    return num_updates(cfg) * cfg.train.num_epochs
