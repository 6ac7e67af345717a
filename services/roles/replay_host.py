"""The replay service of a run, hosted in a Ray actor.

The table is created with the run's spec and a rate limiter that keeps the fused trainer's
updates per env step (run_config.samples_per_insert, with an error buffer so actors and
learner don't lock-step); checkpoints go to the run directory and are restored when the
actor starts, so a replay that Ray restarts after a crash comes back with its contents
and counters, on its previous port when that is free.
"""
from __future__ import annotations

import os

from decadqn_core import config as C
from services import run_config as RC
from services.replay.server import ReplayServer, ServerConfig, TableConfig
from services.replay.spec import TableSpec
from services.roles.role_base import role_logger


def server_config(cfg: C.Config, spec: TableSpec, *, host: str, port: int, token: str | None,
                  checkpoint_dir: str | None) -> ServerConfig:
    sc, t = RC.parse(cfg), cfg.train
    table = TableConfig(max_size=t.buffer_size, min_size=RC.min_size(cfg),
                        samples_per_insert=RC.samples_per_insert(cfg, sc), error_buffer=RC.error_buffer(cfg, sc),
                        spec=spec, seed=t.seed)
    return ServerConfig(host=host, port=port, tables=[table], token=token, checkpoint_dir=checkpoint_dir,
                        checkpoint_interval_s=sc.replay_checkpoint_interval_s, checkpoint_keep=sc.keep_checkpoints,
                        workers=RC.replay_workers(sc), **RC.server_tls(sc))


class ReplayHost:
    def __init__(self, cfg: C.Config, spec: TableSpec, *, host: str, port: int, token: str | None,
                 checkpoint_dir: str | None, run_dir: str | None = None, metrics_name: str | None = None):
        self.log = role_logger(run_dir, "replay")
        self.server = ReplayServer(server_config(cfg, spec, host=host, port=port, token=token,
                                                 checkpoint_dir=checkpoint_dir))
        # The previous port if it is free, else any: the restored table is not restored twice.
        self.server.start(any_port_if_taken=True)
        table = next(iter(self.server.tables.values()))
        self.restored = table.stats.last_checkpoint_path or None
        self.address = f"{host}:{self.server.port}"
        self.log.info("serving on %s; restored %s (%d sequences, %d inserts)", self.address, self.restored,
                      table.size, table.limiter.inserts)
        self.metrics = None
        if metrics_name is not None:
            from services.observe import metrics as M

            # An exporter of our own on the server's registry: it outlives server.stop() by
            # linger_s, so the final fill and counters are scraped.
            self.metrics = M.serve_registry(cfg, metrics_name, self.server.metrics.registry, "replay")

    def info(self, writers: bool = False) -> dict:
        """The table's counters; writers: also every writer's account (for the run's summary)."""
        d = next(iter(self.server.tables.values())).info()
        return {"size": d["size"], "inserts": d["inserts"], "samples": d["samples"],
                "cursor": d["rate_limiter"]["cursor"], "restored": self.restored, "address": self.address,
                "pid": os.getpid(), "writer_gaps": d["writer_gaps"],
                "checkpoint_errors": [e for e in self.server.checkpoint_errors.values() if e],
                "final_checkpoint_errors": list(self.server.final_checkpoint_errors),
                **({"writers": next(iter(self.server.writer_accounts().values()))} if writers else {})}

    def align_samples(self, consumed: int) -> int:
        change = next(iter(self.server.tables.values())).align_samples(consumed)
        if change:
            self.log.info("rate limiter: samples set to the learner's %d (%+d sequences)", consumed, change)
        return change

    def checkpoint(self) -> str | None:
        self.server.checkpoint_all()
        return next(iter(self.server.tables.values())).stats.last_checkpoint_path or None

    def stop(self) -> None:
        self.server.stop()
        if self.metrics is not None:
            self.metrics.close_later()
