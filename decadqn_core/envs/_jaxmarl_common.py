"""Small pieces shared by the jaxmarl-backed adapters."""
from __future__ import annotations

import contextlib
import os
import sys
import types
from typing import Any, Sequence
import warnings

import jax
import jax.numpy as jnp


def stack_agents(values: dict, agents: Sequence[str]) -> jax.Array:
    return jnp.stack([values[a] for a in agents])


def select_tree(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Leafwise `pred ? on_true : on_false` for two pytrees of the same structure."""
    return jax.tree.map(lambda t, f: jax.lax.select(pred, t, f), on_true, on_false)


def import_jaxmarl():
    """The `jaxmarl` package, its import-time chatter sent to stderr.

    jaxmarl's environments/__init__ print()s "Importing submoduled environments..." and
    "Submoduled environments not found. Skipping import." to stdout, which would corrupt the one
    JSON document of `decadqn params --json` and the like. Call this before any
    `from jaxmarl... import ...`: the first import runs that code, later ones find the module
    cached and print nothing.
    """
    if "jaxmarl" not in sys.modules:
        _stand_in_for_unused_environments()
        with _stdout_to_stderr():
            import jaxmarl  # noqa: F401
    return sys.modules["jaxmarl"]


# jaxmarl's environments/__init__ imports every environment it has, and some do JAX work at
# module level: STORM, the coin game, JaxNav (matplotlib too), Hanabi, MPE, the switch riddle
# cost ~3.2 s of a ~4.6 s import on a 2-core CPU, in every process that makes an environment
# (each role, each CLI run, each sweep task). decadqn adapts only SMAX and the Overcookeds.
UNUSED_ENVIRONMENTS = ("storm", "coin_game", "jaxnav", "hanabi", "mpe", "switch_riddle")


def _stand_in_for_unused_environments() -> None:
    """Modules for the environments above whose every name is a callable that raises: the
    package's `from .storm import InTheGrid` finds the stand-in, and only using one fails.
    A process that imported jaxmarl itself before decadqn has them all, and DECADQN_JAXMARL_ALL=1
    keeps them all too."""
    if os.environ.get("DECADQN_JAXMARL_ALL") == "1":
        return
    for name in UNUSED_ENVIRONMENTS:
        full = f"jaxmarl.environments.{name}"
        if full not in sys.modules:
            sys.modules[full] = _StandIn(full)


class _StandIn(types.ModuleType):
    def __getattr__(self, attr: str):
        if attr.startswith("__"):
            raise AttributeError(attr)
        module = self.__name__

        def unavailable(*_args, **_kwargs):
            raise ImportError(f"{module}.{attr}: decadqn did not load this jaxmarl environment (it adapts SMAX and "
                              "Overcooked); import jaxmarl before decadqn, or set DECADQN_JAXMARL_ALL=1, to have "
                              "them all")
        unavailable.__name__ = attr
        return unavailable


@contextlib.contextmanager
def _stdout_to_stderr():
    """Inside, both sys.stdout and file descriptor 1 write to stderr; afterwards all is as before.

    sys.stdout alone (contextlib.redirect_stdout) is not enough: jaxmarl's mabrax module, imported
    on the way, sets `sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__` after silencing
    brax, and the chatter comes after that. Hence fd 1 too, and both streams put back at the end
    (so an importer's own sys.stdout/sys.stderr, e.g. pytest's capture, survive the import).
    """
    streams = sys.stdout, sys.stderr
    _flush(sys.stdout, sys.__stdout__)
    saved_fd = None
    try:
        saved_fd = os.dup(1)
        os.dup2(2, 1)
    except OSError:  # no fd 1 or 2 (a closed stdio): sys.stdout is all there is to redirect
        if saved_fd is not None:
            os.close(saved_fd)
            saved_fd = None
    try:
        sys.stdout = sys.stderr
        yield
    finally:
        _flush(sys.stdout, sys.__stdout__, sys.stderr)
        if saved_fd is not None:
            os.dup2(saved_fd, 1)
            os.close(saved_fd)
        sys.stdout, sys.stderr = streams


def _flush(*streams) -> None:
    for stream in streams:
        try:
            if stream is not None:
                stream.flush()
        except (OSError, ValueError):  # closed or detached
            pass


def make_jaxmarl(name: str, **kwargs):
    """jaxmarl.make without the Overcooked v1 DeprecationWarning (we run v1 on purpose, for Appendix C)."""
    jaxmarl = import_jaxmarl()

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return jaxmarl.make(name, **kwargs)
