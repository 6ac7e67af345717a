"""The finite Dec-POMDP problem files shipped with decadqn (package data), found by name.

`decadqn tabular dectiger` and the tests read these, so they work from any directory and
from an installed wheel. Their sources and licence are in NOTICE.md beside them.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path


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
