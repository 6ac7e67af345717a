"""Where the suite's tests run (tests/conftest.py): the files that share the session's Ray
head are one unit of work for xdist, so one worker starts one head for all of them; and what
a session leaves behind: none of its temporary directories; and the ports its servers
restart on."""
from __future__ import annotations

import os
from pathlib import Path
import subprocess
import sys
import types

import pytest
from ray_head import SHARED_HEAD_FILES, SHARED_HEAD_SCOPE, free_port

TESTS = Path(__file__).resolve().parent


@pytest.fixture
def root_conftest(request):
    return request.config.pluginmanager.get_plugin(str(TESTS / "conftest.py"))


def _config(dist: str):
    values = {"dist": dist, "tx": ["2*popen"], "numprocesses": 2}
    return types.SimpleNamespace(getvalue=values.get, option=types.SimpleNamespace(**values))


def test_the_files_that_share_the_ray_head_are_one_unit_of_work(root_conftest):
    sched = root_conftest.pytest_xdist_make_scheduler(_config("loadfile"), None)
    for path in SHARED_HEAD_FILES:
        assert (TESTS.parent / path).exists(), path
        assert sched._split_scope(f"{path}::test_x[a-b]") == SHARED_HEAD_SCOPE
    # Every other file is its own, as with xdist's loadfile.
    assert sched._split_scope("tests/services/test_local_e2e.py::test_x") == "tests/services/test_local_e2e.py"
    assert sched._split_scope("tests/core/test_losses.py::T::test_y") == "tests/core/test_losses.py"
    # Another --dist is xdist's own.
    assert root_conftest.pytest_xdist_make_scheduler(_config("load"), None) is None


def test_a_test_outside_those_files_cannot_ask_for_the_shared_head(root_conftest):
    inside = types.SimpleNamespace(nodeid="tests/services/test_faults.py::t", fixturenames=["shared_ray_head"])
    outside = types.SimpleNamespace(nodeid="tests/core/test_new.py::t", fixturenames=["tmp_path", "shared_ray_head"])
    root_conftest.pytest_collection_modifyitems(None, [inside])
    with pytest.raises(pytest.UsageError, match="tests/core/test_new.py .*SHARED_HEAD_FILES"):
        root_conftest.pytest_collection_modifyitems(None, [inside, outside])


def test_a_session_removes_its_temporary_directories(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    # A session of its own, as from a shell: none of this session's directories or settings.
    ours = ("PYTEST_", "DECADQN_SUITE_", "DECADQN_PROM_SD_DIR", "RAY_AUTH_TOKEN_PATH")
    env = {k: v for k, v in os.environ.items() if not k.startswith(ours)}
    env.update(TMPDIR=str(tmp))
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          f"{Path(__file__)}::test_the_files_that_share_the_ray_head_are_one_unit_of_work"],
                         cwd=TESTS.parent, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "1 passed" in out.stdout and "suite cost" in out.stdout
    assert sorted(p.name for p in tmp.iterdir() if p.name.startswith("decadqn-")) == []


def test_free_port_gives_ports_no_connection_or_port_0_bind_is_given():
    """A server a test kills and restarts on its port must find it free: the kernel gives
    ports of its ephemeral range to any connect() or bind to 0 on the machine, so one from
    there can be taken in between (a CI run's replay restart failed with EADDRINUSE)."""
    low, high = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    if low - 20000 < 1000:
        pytest.skip(f"this machine's ephemeral range {low}-{high} leaves no range below it")
    ports = [free_port() for _ in range(50)]
    assert all(20000 <= p < low for p in ports), ports
    assert len(set(ports)) == len(ports)


def test_two_xdist_workers_draw_free_ports_from_shares_that_do_not_meet(monkeypatch):
    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    if low - 20000 < 1000:
        pytest.skip("no range below the ephemeral one")
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "3")
    for index in range(3):
        monkeypatch.setenv("PYTEST_XDIST_WORKER", f"gw{index}")
        assert {(free_port() - 20000) % 3 for _ in range(20)} == {index}
