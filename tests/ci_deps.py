"""A dependency a test needs and this machine lacks (a Prometheus server, promtool, a pinned
test package): under CI (the environment variable CI set to a true value; CI runs with
CI=true) the test fails, so that a green CI run cannot hide a feature it never exercised;
elsewhere the test is skipped, or goes on without that part, as before.

tests/ is on sys.path through its conftest.py: `from ci_deps import missing_dependency`."""
from __future__ import annotations

import importlib
import os
from types import ModuleType

import pytest

_NOT_TRUE = {"", "0", "false", "no", "off"}


def under_ci() -> bool:
    """CI set to a true value (true, 1, yes, ...); unset, empty, 0, false, no or off is not CI."""
    return os.environ.get("CI", "").strip().lower() not in _NOT_TRUE


def missing_dependency(what: str, hint: str, *, skip: bool = True) -> None:
    """`what` is missing (`hint`: how to get it). Under CI: pytest.fail. Otherwise pytest.skip,
    or, with skip=False, return so that the caller goes on without it (and reports it)."""
    message = f"{what} is missing: {hint}"
    if under_ci():
        pytest.fail(f"{message} (CI is set: a missing dependency fails the test instead of skipping it)",
                    pytrace=False)
    if skip:
        pytest.skip(message)


def import_or_missing(name: str, hint: str) -> ModuleType:
    """pytest.importorskip that fails under CI."""
    try:
        return importlib.import_module(name)
    except ImportError:
        missing_dependency(f"the {name} package", hint)
        raise  # not reached: missing_dependency fails or skips
