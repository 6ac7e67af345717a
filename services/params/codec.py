"""Agent parameter trees <-> flat name -> array maps, the form they travel in.

A leaf is named by the '/'-joined keys of its path (e.g. `params/rnn/kernel`), so the map
is readable in a debugger and independent of flax's container types.
"""
from __future__ import annotations

from collections.abc import Mapping

from flax import traverse_util
import numpy as np

SEP = "/"


def flatten(tree: Mapping) -> dict[str, np.ndarray]:
    flat = traverse_util.flatten_dict(dict(tree), sep=SEP)
    return {name: np.asarray(leaf) for name, leaf in sorted(flat.items())}


def unflatten(flat: Mapping[str, np.ndarray]) -> dict:
    return traverse_util.unflatten_dict(dict(flat), sep=SEP)


def same_structure(flat: Mapping[str, np.ndarray], template: Mapping[str, np.ndarray]) -> str | None:
    """Why `flat` cannot replace `template` (names, shapes, dtypes), or None if it can."""
    if set(flat) != set(template):
        missing, extra = sorted(set(template) - set(flat)), sorted(set(flat) - set(template))
        return f"parameter names differ: missing {missing[:3]}, unexpected {extra[:3]}"
    for name, t in template.items():
        a = flat[name]
        if a.shape != t.shape or a.dtype != t.dtype:
            return f"parameter {name}: got {a.dtype}{list(a.shape)}, expected {t.dtype}{list(t.shape)}"
    return None
