"""A fused (one-process) training run with its Prometheus metrics.

`decadqn train --mode fused` and the sweep's fused runs both come through here, so every
fused run exports the same metrics and announces itself to Prometheus the same way.
"""
from __future__ import annotations

from pathlib import Path

from decadqn_core import config as C
from decadqn_core.curves import RunDir


def train(cfg: C.Config, run: RunDir, *, run_label: str | None = None, progress: bool | None = None) -> dict:
    """Train cfg into `run`, exporting its curve rows as metrics (services.metrics of cfg) and
    to the loggers of cfg.logging, with the run's provenance.json.

    Returns the fused trainer's summary. `run_label` is the `run` label of the metrics
    (default: the run directory's name).
    """
    from decadqn_core.fused import FusedTrainer
    from services import metrics as M

    served = M.serve_run_metrics(cfg, run_label or run.path.name, role="fused")
    on_row = None
    if served is not None:
        served.set_staleness(0)  # one program: the agents always act with the newest parameters

        def on_row(row: dict) -> None:
            served.observe_row(row)
            if row.get("kind") == "train":
                # Every gradient step is a new parameter version in fused mode.
                served.set_param_version(row["grad_steps"])

        print(f"metrics: http://{served.exporter.address}/metrics (discovery file {served.target.path})",
              flush=True)
    try:
        run.begin(cfg, "fused")
        out = FusedTrainer(cfg).train(run, progress=progress, on_row=on_row)
    finally:
        if served is not None:
            served.close()
        run.end()
    return out["summary"]


def run_fused(cfg: C.Config) -> int:
    """What `decadqn train --mode fused` does: a new run directory, training, a short report."""
    import sys

    from services import metrics as M
    from services.run_plot import finish

    try:
        M.parse_config(cfg)  # a bad services.metrics fails before anything is created or compiled
    except C.ConfigError as exc:
        print(f"decadqn train: {exc}", file=sys.stderr)
        return 2
    run = RunDir.create(cfg, "fused")
    print(f"run directory: {run.path}", flush=True)
    s = train(cfg, run)
    print(f"done: {s['env_steps']} env steps, {s['grad_steps']} gradient steps in {s['wall_s']:.0f} s "
          f"({s['env_steps_per_s']:.0f} env steps/s)")
    for line in finish(run.path, s, cfg.env.name == "smax"):
        print(line)
    print(f"curve: {run.curves}")
    print(f"summary: {run.path / 'summary.json'}")
    return 0


def train_into(cfg: C.Config, path: str | Path, *, run_label: str | None = None,
               progress: bool | None = False) -> dict:
    """Train into exactly `path` (the sweep's deterministic run directories): a stale
    curves file of an interrupted attempt is dropped first, so curves hold one attempt."""
    run = RunDir(path)
    for name in ("curves.jsonl", "summary.json"):
        (run.path / name).unlink(missing_ok=True)
    run.write_config(cfg)
    return train(cfg, run, run_label=run_label, progress=progress)
