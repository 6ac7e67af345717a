"""What every role process shares: JAX settings for a shared machine, a log file in the
run directory, and a main loop on a background thread, so that the Ray actor keeps
answering status/stop calls while it works."""
from __future__ import annotations

import logging
import os
from pathlib import Path
import threading
import time
import traceback

from decadqn_core.watchdog import Watchdog
from decadqn_files.private import compile_cache_min_secs, resolve_compile_cache


def jax_env(threads: int, compile_cache: str) -> dict[str, str]:
    """Environment variables for a role process: one XLA host device, `threads` threads,
    and a persistent compilation cache so that roles compiling the same program (actors)
    and later runs pay the compile once. Must be set before JAX is imported."""
    flags = ["--xla_force_host_platform_device_count=1"]
    if threads == 1:
        flags.append("--xla_cpu_multi_thread_eigen=false")
    env = {
        "XLA_FLAGS": " ".join(flags),
        "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
        "OPENBLAS_NUM_THREADS": str(threads), "TF_CPP_MIN_LOG_LEVEL": "2",
    }
    compile_cache = resolve_compile_cache(compile_cache)
    if compile_cache:
        env.update({
            "JAX_COMPILATION_CACHE_DIR": compile_cache,
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": str(compile_cache_min_secs()),
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
        })
    return env


def role_logger(run_dir: str | None, role: str) -> logging.Logger:
    log = logging.getLogger(f"decadqn.{role}")
    log.setLevel(logging.INFO)
    if run_dir and not any(isinstance(h, logging.FileHandler) for h in log.handlers):
        path = Path(run_dir) / "logs" / f"{role}.log"
        path.parent.mkdir(parents=True, exist_ok=True)
        handler = logging.FileHandler(path)
        handler.setFormatter(logging.Formatter(f"%(asctime)s {role}[{os.getpid()}] %(levelname)s %(message)s"))
        log.addHandler(handler)
        for name in ("services", "grpc"):  # the clients' reconnect messages go to the same file
            logging.getLogger(name).addHandler(handler)
            logging.getLogger(name).setLevel(logging.INFO)
    return log


class Worker:
    """Runs self.main() on a thread; records its failure for status()."""

    def __init__(self, name: str, log: logging.Logger):
        self.name, self.log = name, log
        self.stopping = threading.Event()
        self.error: str | None = None
        self.finished = False
        self.started_at = time.time()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        try:
            self.main()
        except Exception:  # noqa: BLE001 - any failure of the role is reported to the driver, not lost
            self.error = traceback.format_exc()
            self.log.error("%s failed:\n%s", self.name, self.error)
        finally:
            self.finished = True

    def main(self) -> None:
        raise NotImplementedError

    def stall_watchdog(self, limit_s: float, metrics=None) -> Watchdog:
        """The role's stall watchdog (decadqn_core/watchdog.py): its report goes to the role's
        log, beside it as <role>.stall.txt, and to stderr; the metric says it fired, then the
        process exits and the driver restarts the role as after a crash."""
        files = [Path(h.baseFilename).with_suffix(".stall.txt") for h in self.log.handlers
                 if isinstance(h, logging.FileHandler)]

        def on_stall(report: str) -> None:
            self.log.error("%s", report)
            if metrics is not None:
                metrics.set_stalled()

        return Watchdog(limit_s, self.name, reports=files, on_stall=on_stall,
                        on_beat=None if metrics is None else metrics.set_progress_time)

    def join(self, timeout: float | None = None) -> bool:
        self._thread.join(timeout)
        return not self._thread.is_alive()
