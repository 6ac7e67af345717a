"""How the cramped_room smoke preset learns, for any overrides, e.g. to compare optimizers or
agent sharing on the same seed (docs/algorithms.md, smoke presets); until issue 12 this was
the CI learning test's statistic (the test now runs the demo's SMAX 3m, in a third of the time):

    .venv/bin/python benchmarks/smoke_learning.py train.optimizer=radam
    .venv/bin/python benchmarks/smoke_learning.py network.share_agent_params=false

Prints the best 3-row mean shaped training return, the sparse return per episode over the
second half of the run, the greedy test returns and the throughput.
"""
from __future__ import annotations

import sys

from decadqn_core import config as C
from decadqn_core.curves import learning_summary
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR


def main(overrides: list[str]) -> None:
    cfg = C.load(CONFIG_DIR / "smoke" / "overcooked_v2_cramped_room.yaml", overrides + ["run.progress_bar=false"])
    out = FusedTrainer(cfg).train(progress=False)
    stats = learning_summary(out["rows"], cfg.train.total_timesteps)
    tests = [round(t["test_return"], 1) for t in out["tests"]]
    print(overrides, f"best shaped {stats['best_shaped_3']:.2f} sparse2nd {stats['sparse_second_half']:.2f} "
          f"tests {tests} "
          f"sps {out['summary']['env_steps_per_s']:.0f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
