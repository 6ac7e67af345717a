"""Session-wide settings that must exist before any test module is imported."""
import os
from pathlib import Path
import shutil
import tempfile

import pytest

# Ray's token authentication (on by default in 2.60) with a token of this test session, set
# before Ray is imported anywhere: Ray reads the mode once, and a cluster started by
# ray.init would otherwise write ~/.ray/auth_token.
_ray_token = Path(tempfile.mkdtemp(prefix="decadqn-ray-token-")) / "auth_token"
_ray_token.write_text("decadqn-tests-" + os.urandom(16).hex())
os.environ["RAY_AUTH_MODE"] = "token"
os.environ["RAY_AUTH_TOKEN_PATH"] = str(_ray_token)


# The runs of the tests announce their exporters in a directory of this session, not in the
# machine's /tmp/decadqn/prometheus_sd that a developer's own Prometheus may watch.
os.environ["DECADQN_PROM_SD_DIR"] = tempfile.mkdtemp(prefix="decadqn-prom-sd-")


# -- tests that need a Prometheus server ------------------------------------------------
# `make test` installs Debian's prometheus when it can. Without it, those tests (or their
# Prometheus part) do not run, and the session says so at the end, in red, with what to run:
# a green suite must not hide that its metrics were never scraped.
_NOT_RUN: list[tuple[str, str]] = []
INSTALL_HINT = "install it with `sudo make prometheus` (Debian: `sudo apt-get install prometheus`), then rerun"


@pytest.fixture
def prometheus_server(request):
    """The prometheus binary, or None (recorded for the end-of-session NOT RUN report)."""
    binary = shutil.which("prometheus")
    if binary is None:
        _NOT_RUN.append((request.node.nodeid, "no `prometheus` on PATH"))
    return binary


def pytest_terminal_summary(terminalreporter):
    if not _NOT_RUN:
        return
    tr = terminalreporter
    tr.section(f"NOT RUN: {len(_NOT_RUN)} test(s) need a Prometheus server", sep="!", red=True, bold=True)
    for nodeid, why in _NOT_RUN:
        tr.line(f"{nodeid}: {why}", red=True)
    tr.line(INSTALL_HINT, red=True)
