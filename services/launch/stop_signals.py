"""SIGINT and SIGTERM routed to one handler while a block runs, and given back after it: what
the distributed driver, a fused run and a sweep's driver each need to stop on Ctrl-C, `kill`
or `ray job stop`. Signal handlers can only be set on the main thread; elsewhere (a sweep
task run in a worker thread) nothing is set and the process keeps its own."""
from __future__ import annotations

import signal
import threading

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignalHandler:
    """Subclasses define _handler(signum, frame); `with` sets it for STOP_SIGNALS."""

    def _handler(self, signum, frame) -> None:
        raise NotImplementedError

    def __enter__(self):
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous = {}
