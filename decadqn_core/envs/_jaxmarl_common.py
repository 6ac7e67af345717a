"""Small pieces shared by the jaxmarl-backed adapters."""
from __future__ import annotations

import contextlib
import os
import sys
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
        with _stdout_to_stderr():
            import jaxmarl  # noqa: F401
    return sys.modules["jaxmarl"]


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
