"""Optional sinks for the curve rows: Weights & Biases and TensorBoard.

RunDir.log hands every row it writes to curves.jsonl to each sink, so both modes log the
same rows. Every numeric entry of a row becomes `<kind>/<key>` (list entries, e.g. the
per-agent `loss_q`, become `<kind>/<key>_<i>`) against the row's `env_steps`. wandb and
tensorboard are imported only when enabled (`pip install 'decadqn[logging]'`).
"""
from __future__ import annotations

import importlib.util
import json
import math
import os
from pathlib import Path
import time

import yaml

from decadqn_core.config import ConfigError, LoggingConfig

STEP = "env_steps"
PACKAGES = {"wandb": "wandb", "tensorboard": "tensorboard"}


def scalars(row: dict) -> dict[str, float]:
    """The row's numbers as `<kind>/<key>`; None (a non-finite value), strings and the x
    axis itself are left out."""
    kind = row.get("kind", "row")
    out = {}
    for key, value in row.items():
        if key in ("kind", STEP):
            continue
        if isinstance(value, (list, tuple)):
            for i, v in enumerate(value):
                if _number(v):
                    out[f"{kind}/{key}_{i}"] = float(v)
        elif _number(value):
            out[f"{kind}/{key}"] = float(value)
    return out


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_available(lc: LoggingConfig) -> None:
    """Fail before the run starts, naming the config field, when an enabled logger's
    package is missing."""
    for field, package in PACKAGES.items():
        if getattr(lc, field) and not (field == "wandb" and lc.wandb_mode == "disabled"):
            if importlib.util.find_spec(package) is None:
                raise ConfigError(f"logging.{field}: true needs the {package} package, which is not installed; "
                                  f"pip install 'decadqn[logging]' (or {package}), or set logging.{field}=false")


def open_sinks(lc: LoggingConfig, run_path: Path, *, name: str, config: dict, provenance: dict) -> list:
    """The sinks lc enables, each already holding the run's config and provenance."""
    check_available(lc)
    sinks: list = []
    try:
        if lc.tensorboard:
            sinks.append(TensorBoardSink(Path(lc.tensorboard_dir or run_path / "tensorboard"), config, provenance))
        if lc.wandb and lc.wandb_mode != "disabled":
            sinks.append(WandbSink(lc, Path(lc.wandb_dir or run_path), name=name, config=config,
                                   provenance=provenance))
    except BaseException:
        for s in sinks:
            s.close()
        raise
    return sinks


def _text(provenance: dict, config: dict) -> dict[str, str]:
    # Markdown: TensorBoard's text plugin renders it; the code blocks keep the layout.
    return {"provenance": "```\n" + json.dumps(provenance, indent=2) + "\n```",
            "config": "```\n" + yaml.safe_dump(config, sort_keys=False) + "```"}


class TensorBoardSink:
    """Event files written with the tensorboard package's own event writer: no TensorFlow
    or PyTorch needed. Scalars are `simple_value`s, which every TensorBoard reader knows."""

    def __init__(self, logdir: Path, config: dict, provenance: dict):
        import numpy as np
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.plugins.text import metadata as text_metadata
        from tensorboard.summary.writer.event_file_writer import EventFileWriter
        from tensorboard.util import tensor_util

        self._event, self._summary = event_pb2.Event, summary_pb2.Summary
        self.logdir = logdir
        logdir.mkdir(parents=True, exist_ok=True)
        self._writer = EventFileWriter(str(logdir))
        meta = text_metadata.create_summary_metadata(display_name=None, description=None)
        values = [self._summary.Value(tag=tag, metadata=meta,
                                      tensor=tensor_util.make_tensor_proto(np.array(text, dtype=object)))
                  for tag, text in _text(provenance, config).items()]
        self._writer.add_event(self._event(wall_time=time.time(), step=0, summary=self._summary(value=values)))

    def log(self, row: dict) -> None:
        values = [self._summary.Value(tag=tag, simple_value=v) for tag, v in scalars(row).items()]
        if values and row.get(STEP) is not None:
            self._writer.add_event(self._event(wall_time=time.time(), step=int(row[STEP]),
                                               summary=self._summary(value=values)))
            # A row is seconds apart at most: flush so that a live TensorBoard shows it.
            self._writer.flush()

    def close(self) -> None:
        self._writer.close()


class WandbSink:
    """One W&B run per training session. `env_steps` is logged as a field and declared the
    x axis of every metric, and W&B's own step just counts log calls: the evaluator's test
    rows arrive after later train rows, and a resumed run restarts at its checkpoint's
    env steps, either of which W&B would drop if env_steps were its step."""

    def __init__(self, lc: LoggingConfig, directory: Path, *, name: str, config: dict, provenance: dict):
        from decadqn_core.provenance import summary_line

        if lc.wandb_mode == "offline":
            # wandb reports its own crashes to Sentry over the network; offline means none.
            os.environ.setdefault("WANDB_ERROR_REPORTING", "false")
        import wandb

        directory.mkdir(parents=True, exist_ok=True)
        git = provenance.get("git", {})
        # W&B would otherwise read git from the working directory, which need not be this
        # code's checkout (`ray job submit --working-dir` copies the tree without .git).
        git_settings = (dict(git_root=git["root"], git_commit=git["commit"]) if git.get("commit")
                        else dict(disable_git=True))
        session = provenance.get("session", 1)
        try:
            self.run = wandb.init(
                project=lc.wandb_project, entity=lc.wandb_entity or None, mode=lc.wandb_mode, dir=str(directory),
                name=name if session == 1 else f"{name}-session{session}", group=name,
                config={**config, "provenance": provenance}, notes=summary_line(provenance),
                # console off: W&B would wrap stdout, under the progress bar and the run's own output.
                settings=wandb.Settings(silent=True, console="off", **git_settings),
                reinit="create_new",
            )
        except Exception as err:  # noqa: BLE001 - re-raised with the config field that enabled it
            raise RuntimeError(f"logging.wandb: wandb.init failed ({type(err).__name__}: {err})") from err
        self.run.define_metric(STEP)
        self.run.define_metric("*", step_metric=STEP)
        where = (f"offline run in {self.run.dir and Path(self.run.dir).parent} (upload with `wandb sync`)"
                 if lc.wandb_mode == "offline" else getattr(self.run, "url", None))
        print(f"wandb: {where}", flush=True)

    def log(self, row: dict) -> None:
        values = scalars(row)
        if values and row.get(STEP) is not None:
            self.run.log({STEP: int(row[STEP]), **values})

    def close(self) -> None:
        self.run.finish()
