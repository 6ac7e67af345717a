"""The progress bar shows on a terminal and nowhere else: redirected to a file (`ray job
logs`, a scheduler's log) every refresh of it was a line of its own."""
from __future__ import annotations

import os
import pty

from decadqn_core import progress


def test_no_bar_when_output_is_not_a_terminal(monkeypatch):
    # pytest captures stdout and stderr: not a terminal.
    assert not progress.on_terminal()
    assert progress.bar(100, True) is None


def test_a_bar_on_a_terminal_and_none_when_disabled(monkeypatch):
    primary, secondary = pty.openpty()
    try:
        with os.fdopen(os.dup(secondary), "w") as tty:
            monkeypatch.setattr("sys.stdout", tty)
            monkeypatch.setattr("sys.stderr", tty)
            assert progress.on_terminal()
            assert progress.bar(100, False) is None
            bar = progress.bar(100, True)
            assert bar is not None and bar.total == 100
            bar.close()
    finally:
        os.close(primary)
        os.close(secondary)
