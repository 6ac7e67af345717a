"""Environment adapters by name; see base.py for the interface."""
from __future__ import annotations

import importlib

from decadqn_core.config import ENV_NAMES, ConfigError, EnvConfig
from decadqn_core.envs.base import EnvAdapter, EnvSpec, TimeStep

_MODULES = {
    "overcooked_v2": "decadqn_core.envs.overcooked_v2",
    "overcooked": "decadqn_core.envs.overcooked_v1",
    "smax": "decadqn_core.envs.smax",
    "matrix_game": "decadqn_core.envs.matrix_game",
    "dpomdp": "decadqn_core.envs.dpomdp",
}


def make_env(cfg: EnvConfig) -> EnvAdapter:
    if cfg.name not in _MODULES:
        raise ConfigError(f"env.name: unknown environment {cfg.name!r}; valid choices: {list(ENV_NAMES)}")
    return importlib.import_module(_MODULES[cfg.name]).make(cfg)


__all__ = ["make_env", "EnvAdapter", "EnvSpec", "TimeStep"]
