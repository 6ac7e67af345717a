"""The five algorithms, each a loss with one shared signature plus, where it has one, the
network that turns per-agent utilities (or the joint history) into a centralized value."""
from __future__ import annotations

import dataclasses
from typing import Callable

from decadqn_core.algos import dec_adqn, factorized
from decadqn_core.algos.common import LossFn, Model
from decadqn_core.config import ALGO_NAMES, ConfigError


@dataclasses.dataclass(frozen=True)
class Algorithm:
    name: str
    loss: LossFn
    build_critic: Callable | None  # (spec, cfg) -> flax module
    init_critic: Callable | None  # (module, key, spec) -> params
    # Dec-ADQN's U and Q_i are separate regressions: each gets its own optimizer and clip.
    separate_optimizers: bool = False


ALGORITHMS = {
    "dec_adqn": Algorithm("dec_adqn", dec_adqn.loss, dec_adqn.build_critic, dec_adqn.init_critic, True),
    "iql": Algorithm("iql", factorized.iql_loss, None, None),
    "vdn": Algorithm("vdn", factorized.vdn_loss, None, None),
    "qmix": Algorithm("qmix", factorized.qmix_loss, factorized.build_qmix, factorized.init_qmix),
    "qplex": Algorithm("qplex", factorized.qplex_loss, factorized.build_qplex, factorized.init_qplex),
}


def get(name: str) -> Algorithm:
    if name not in ALGORITHMS:
        raise ConfigError(f"algo.name: unknown algorithm {name!r}; valid choices: {list(ALGO_NAMES)}")
    return ALGORITHMS[name]


__all__ = ["Algorithm", "ALGORITHMS", "get", "Model"]
