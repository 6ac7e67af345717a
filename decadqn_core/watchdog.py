"""A stall watchdog: a process whose loop stops making progress dumps every thread's Python
stack, says what it was doing, and exits, instead of hanging silently.

A hang is the worst failure a training service has: nothing says anything and a sweep slot
is lost for good (the batched-QR deadlock of docs/algorithms.md sat at 0% CPU until killed).
The loop calls `beat(what)` whenever it moves; a daemon thread checks that the last beat is
younger than `limit_s`. A stalled thread is usually blocked in native code (XLA waiting on
its pool), where no Python exception can reach it, so the watchdog ends the process itself
(`os._exit(EXIT_STALLED)`) after writing its report: the caller that owns the process (the
CLI, a sweep, the driver that restarts roles) sees a failed run, not a silent one.

A process that is stopped (SIGSTOP, Ctrl-Z, a suspended Slurm job) is not stalled: the time
that the watchdog's own thread could not run is not counted.
"""
from __future__ import annotations

import faulthandler
import os
from pathlib import Path
import sys
import threading
import time
from typing import Callable, Iterable

EXIT_STALLED = 70  # EX_SOFTWARE: an internal error, not a usage error


class Watchdog:
    """`limit_s` <= 0 disables it. `reports`: files that get the stall report (a run's
    directory's stall.txt); it always goes to stderr. `on_stall(report)`: called first (a
    metric, a summary) and must not block. `exit` False only in tests that check the report."""

    def __init__(self, limit_s: float, name: str, *, reports: Iterable[str | Path] = (),
                 on_stall: Callable[[str], None] | None = None, on_beat: Callable[[float], None] | None = None,
                 exit: bool = True, poll_s: float | None = None):
        self.limit_s = float(limit_s)
        self.name = name
        self.reports = [Path(p) for p in reports]
        self._on_stall, self._on_beat, self._exit = on_stall, on_beat, exit
        self._poll = poll_s if poll_s is not None else max(0.05, min(5.0, self.limit_s / 20))
        self._lock = threading.Lock()
        self._last, self._what = time.monotonic(), "starting"
        self._stop = threading.Event()
        self.stalled: str | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> "Watchdog":
        if self.limit_s > 0 and self._thread is None:
            self._thread = threading.Thread(target=self._watch, name=f"watchdog:{self.name}", daemon=True)
            self._thread.start()
        return self

    def beat(self, what: str = "") -> None:
        now = time.monotonic()
        with self._lock:
            self._last = now
            if what:
                self._what = what
        if self._on_beat is not None:
            self._on_beat(time.time())

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> "Watchdog":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _watch(self) -> None:
        polled = time.monotonic()
        while not self._stop.wait(self._poll):
            now = time.monotonic()
            # This thread woke far later than it asked to: the process was not running (SIGSTOP, a
            # Ctrl-Z, a suspended Slurm job, a paused container or VM), and neither was its loop.
            # The monotonic clock went on, so without this a run stopped for longer than the limit
            # would be killed as stalled the moment it is continued. A loop that hangs is still
            # caught: a hung loop does not stop this thread from waking on time.
            missed = now - polled - self._poll
            polled = now
            not_running = missed > max(1.0, self._poll)
            with self._lock:
                if not_running:
                    self._last = min(now, self._last + missed)
                idle, what = now - self._last, self._what
            if not_running:  # said outside the lock, which the loop's beat() takes
                self._not_running(missed)
            if idle > self.limit_s:
                self._fire(idle, what)
                return

    def _not_running(self, missed: float) -> None:
        try:
            sys.stderr.write(f"decadqn watchdog: {self.name} did not run for {missed:.0f} s (the process was stopped, "
                             "or the machine did not schedule it); that time is not counted as a stall\n")
            sys.stderr.flush()
        except (OSError, ValueError):
            pass

    def _fire(self, idle: float, what: str) -> None:
        head = (f"decadqn watchdog: {self.name} made no progress for {idle:.0f} s (limit {self.limit_s:g} s; "
                f"last: {what}); every thread's Python stack follows, then the process exits {EXIT_STALLED}. "
                "A run that stalls in XLA is a bug: report these stacks.")
        self.stalled = head
        if self._on_stall is not None:
            try:
                self._on_stall(head)
            except Exception as exc:  # noqa: BLE001 - the report and the exit matter more
                print(f"decadqn watchdog: on_stall failed: {exc!r}", file=sys.stderr)
        for path in self.reports:
            try:
                with open(path, "w") as f:
                    f.write(head + "\n\n")
                    f.flush()
                    faulthandler.dump_traceback(file=f, all_threads=True)
            except OSError as exc:
                print(f"decadqn watchdog: could not write {path}: {exc}", file=sys.stderr)
        try:
            sys.stderr.write(head + "\n")
            sys.stderr.flush()
            faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        if self._exit:
            sys.stdout.flush()
            os._exit(EXIT_STALLED)
