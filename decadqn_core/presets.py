"""Finding the shipped YAML presets by short name (`cramped_room`, `smax/3m`, `smoke/smax_3m`)."""
from __future__ import annotations

from pathlib import Path

from decadqn_core import shipped
from decadqn_core.config import OVERCOOKED_V2_LAYOUTS, SMAX_MAPS, ConfigError

CONFIG_DIR = shipped.directory("configs")


def resolve(name: str) -> Path:
    """A path to a YAML file, or a short name of a `paper` preset."""
    p = Path(name)
    if p.suffix in (".yaml", ".yml"):
        return p
    key = name.replace(":", "/")
    candidates = [CONFIG_DIR / f"{key}.yaml", CONFIG_DIR / "paper" / f"{key.replace('/', '_')}.yaml"]
    if key in OVERCOOKED_V2_LAYOUTS:
        candidates.insert(0, CONFIG_DIR / "paper" / f"overcooked_v2_{key}.yaml")
    if key in SMAX_MAPS:
        candidates.insert(0, CONFIG_DIR / "paper" / f"smax_{key}.yaml")
    for c in candidates:
        if c.exists():
            return c
    valid = sorted(str(f.relative_to(CONFIG_DIR).with_suffix("")) for f in CONFIG_DIR.rglob("*.yaml")
                   if not f.name.endswith("_base.yaml") and "sweeps" not in f.parts)
    raise ConfigError(f"unknown preset {name!r}; valid choices: {valid} (or a path to a .yaml file)")
