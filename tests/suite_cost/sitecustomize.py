"""Loaded by every Python process the test suite starts (tests/conftest.py puts this folder
on PYTHONPATH): counts what the suite costs, for the summary at its end."""
import os

if os.environ.get("DECADQN_SUITE_COST_DIR"):
    import suite_cost_hooks

    suite_cost_hooks.install()
