"""A cooperative matrix game (2 agents, one shared payoff table) as a one-state Dec-POMDP.

YAML: `payoff: [[8, -12, -12], [-12, 0, 0], [-12, 0, 6]]`, rows = agent 1's actions,
columns = agent 2's. One state, one observation per agent, so horizon 1 is the one-shot
game (a longer horizon would be the game repeated without any information).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import yaml

from .errors import MatrixGameError
from .model import DecPOMDP

_KEYS = ("payoff", "name", "description")


def read_matrix_game(path: str | Path) -> DecPOMDP:
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise MatrixGameError(f"not valid YAML: {getattr(exc, 'problem', exc)}",
                              mark.line + 1 if mark else None, str(path)) from None
    if not isinstance(data, dict):
        raise MatrixGameError("expected a mapping with a 'payoff' table", None, str(path))
    unknown = sorted(set(data) - set(_KEYS))
    if unknown:
        raise MatrixGameError(f"unknown field(s) {unknown}; valid fields: {list(_KEYS)}", None, str(path))
    if "payoff" not in data:
        raise MatrixGameError("missing field 'payoff': expected a list of rows of numbers", None, str(path))
    return matrix_game(data["payoff"], source=str(path))


def matrix_game(payoff, source: str | None = None) -> DecPOMDP:
    if not isinstance(payoff, list) or not payoff or not all(isinstance(r, list) and r for r in payoff):
        raise MatrixGameError("field 'payoff': expected a non-empty list of non-empty rows", None, source)
    widths = {len(r) for r in payoff}
    if len(widths) != 1:
        raise MatrixGameError(f"field 'payoff': rows must have equal length, got lengths {sorted(widths)}",
                              None, source)
    for i, row in enumerate(payoff):
        for j, x in enumerate(row):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise MatrixGameError(f"field 'payoff' row {i} column {j}: expected a finite number, got {x!r}",
                                      None, source)
    table = np.asarray(payoff, dtype=float)
    rows, cols = table.shape
    n_ja = rows * cols
    return DecPOMDP(
        agent_names=("0", "1"), state_names=("game",),
        action_names=(tuple(f"row{k}" for k in range(rows)), tuple(f"col{k}" for k in range(cols))),
        observation_names=(("none",), ("none",)), discount=1.0, initial=np.ones(1),
        transitions=np.ones((n_ja, 1, 1)), observations=np.ones((n_ja, 1, 1)),
        rewards=table.reshape(n_ja, 1, 1, 1).copy(),
    )
