"""The finite Dec-POMDP problem files shipped with decadqn (package data), found by name.

`decadqn tabular dectiger` and the tests read these, so they work from any directory and
from an installed wheel. Their sources and licence are in NOTICE.md beside them.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

# Undiscounted finite-horizon optima of the shipped problems (rounded), (name, horizon) ->
# value; sources in docs/reference.md, "Finite Dec-POMDPs". The tests check DAPI against
# them and benchmarks/neural_vs_exact.py reports them beside the learned policies.
PUBLISHED_OPTIMA = {
    ("dectiger", 2): -4.0, ("dectiger", 3): 5.190812, ("dectiger", 4): 4.802755,
    ("broadcastChannel", 2): 2.0, ("broadcastChannel", 3): 2.99, ("broadcastChannel", 4): 3.89,
    ("recycling", 2): 7.0, ("recycling", 3): 10.660125, ("recycling", 4): 13.38,
}


def names() -> list[str]:
    """The shipped problems' names (file names without `.dpomdp`)."""
    return sorted(p.name[: -len(".dpomdp")] for p in resources.files(__name__).iterdir()
                  if p.name.endswith(".dpomdp"))


def path(name: str) -> Path:
    """The file of a shipped problem, by name (`dectiger` or `dectiger.dpomdp`)."""
    stem = name[: -len(".dpomdp")] if name.endswith(".dpomdp") else name
    if stem not in names():
        raise KeyError(f"no shipped problem {name!r}; valid choices: {names()}")
    # Package data of a regular (non-zip) install is a real file: the parser opens it by path.
    return Path(str(resources.files(__name__) / f"{stem}.dpomdp"))
