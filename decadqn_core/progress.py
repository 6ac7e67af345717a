"""The training progress bar, in every mode: shown only on a terminal. Where output goes to
a file (`ray job logs`, a scheduler's log, a pipe) each refresh would be a line of its own,
thousands per run; the curves and the driver's log say the same there."""
from __future__ import annotations

import sys


def on_terminal() -> bool:
    return sys.stdout.isatty() and sys.stderr.isatty()


def bar(total: int, enabled: bool):
    """A tqdm bar over `total` env steps, or None when disabled or not on a terminal."""
    if not enabled or not on_terminal():
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="step", unit_scale=True, dynamic_ncols=True)
