"""tests/ci_deps.py: with CI set to a true value (CI runs with CI=true) a missing Prometheus,
promtool or pinned test package fails the test; without it the test is skipped (or goes on
without that part), as before. Pure Python: pytest runs a generated test file in this process."""
from pathlib import Path
import shutil

import pytest

pytest_plugins = ["pytester"]

PROBE = """
from ci_deps import import_or_missing, missing_dependency


def test_skipped_without_ci():
    missing_dependency("the widget", "install the widget")


def test_goes_on_without_it():
    missing_dependency("the widget", "install the widget", skip=False)


def test_a_package():
    import_or_missing("no_such_package_of_decadqn", "pip install it")
"""


def run_probe(pytester, monkeypatch, ci):
    if ci is None:
        monkeypatch.delenv("CI", raising=False)
    else:
        monkeypatch.setenv("CI", ci)
    pytester.syspathinsert(Path(__file__).parent)  # ci_deps
    pytester.makepyfile(test_probe=PROBE)
    return pytester.runpytest("-rfs", "-p", "no:cacheprovider")


@pytest.mark.parametrize("ci", ["true", "1", "yes", "TRUE"])
def test_under_ci_a_missing_dependency_fails(pytester, monkeypatch, ci):
    result = run_probe(pytester, monkeypatch, ci)
    result.assert_outcomes(failed=3)
    result.stdout.fnmatch_lines(["*the widget is missing: install the widget (CI is set*",
                                 "*the no_such_package_of_decadqn package is missing: pip install it (CI is set*"])


@pytest.mark.parametrize("ci", [None, "", "false", "0", "no"])
def test_without_ci_it_skips_or_goes_on(pytester, monkeypatch, ci):
    result = run_probe(pytester, monkeypatch, ci)
    result.assert_outcomes(passed=1, skipped=2)
    result.stdout.fnmatch_lines(["*SKIPPED*the widget is missing: install the widget"])
    result.stdout.no_fnmatch_line("*CI is set*")


def test_the_prometheus_server_fixture_fails_under_ci(request, monkeypatch):
    """tests/conftest.py's prometheus_server: under CI, no `prometheus` fails the test instead
    of the NOT RUN report (without CI it returns None and reports it, see docs/testing.md)."""
    monkeypatch.setattr(shutil, "which", lambda *a, **k: None)
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match=r"a Prometheus server \(no `prometheus` on PATH\) is missing"):
        request.getfixturevalue("prometheus_server")
