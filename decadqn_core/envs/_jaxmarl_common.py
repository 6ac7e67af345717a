"""Small pieces shared by the jaxmarl-backed adapters."""
from __future__ import annotations

import warnings
from typing import Any, Sequence

import jax
import jax.numpy as jnp


def stack_agents(values: dict, agents: Sequence[str]) -> jax.Array:
    return jnp.stack([values[a] for a in agents])


def select_tree(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Leafwise `pred ? on_true : on_false` for two pytrees of the same structure."""
    return jax.tree.map(lambda t, f: jax.lax.select(pred, t, f), on_true, on_false)


def make_jaxmarl(name: str, **kwargs):
    """jaxmarl.make without the Overcooked v1 DeprecationWarning (we run v1 on purpose, for Appendix C)."""
    import jaxmarl

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return jaxmarl.make(name, **kwargs)
