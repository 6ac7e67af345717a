"""The suite compiles with most of XLA's optimisation off, and `learning` tests at full
optimisation (tests/conftest.py): both halves, in this process and in what it starts."""
import os
import subprocess
import sys

import jax
import pytest

PROBE = ("import jax, os; print(jax.config.read('jax_disable_most_optimizations'), "
         "os.environ['JAX_DISABLE_MOST_OPTIMIZATIONS'])")


def _set_by_env() -> bool:
    return os.environ.get("JAX_DISABLE_MOST_OPTIMIZATIONS", "0").lower() in ("1", "true")


def test_a_test_compiles_as_the_session_says():
    # "1" unless the developer ran the suite with JAX_DISABLE_MOST_OPTIMIZATIONS=0.
    assert "JAX_DISABLE_MOST_OPTIMIZATIONS" in os.environ
    assert jax.config.read("jax_disable_most_optimizations") is _set_by_env()


@pytest.mark.learning
@pytest.mark.subprocess
def test_a_learning_test_compiles_at_full_optimisation_here_and_in_what_it_starts():
    assert jax.config.read("jax_disable_most_optimizations") is False
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=dict(os.environ),
                         check=True).stdout.split()
    assert out == ["False", "0"]


def test_after_a_learning_test_the_session_setting_is_back():
    assert jax.config.read("jax_disable_most_optimizations") is _set_by_env()
