"""Where the files decadqn ships beside its code live: the YAML presets (`configs/`) and the
gRPC contracts (`proto/`).

The repository keeps them at its top level, their one source. A wheel carries a copy as
package data under `decadqn_core/_shipped/` (made by setup.py at build time), so an
installed package finds them with no source tree; a source checkout or an editable install
reads the repository's own.
"""
from __future__ import annotations

from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent
PACKAGED = _PACKAGE / "_shipped"
SHIPPED = ("configs", "proto")


def directory(name: str) -> Path:
    """The directory of `configs` or `proto`: the packaged copy if this is an installed
    wheel, else the source tree's."""
    if name not in SHIPPED:
        raise KeyError(f"{name!r} is not shipped; valid choices: {list(SHIPPED)}")
    packaged = PACKAGED / name
    return packaged if packaged.is_dir() else _PACKAGE.parent / name
