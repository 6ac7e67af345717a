"""The netns tool runs as root: no secret of its own in a file others read, no directory
at a predictable name, no write through a symlink someone planted. (No namespaces here:
these are the tool's file handling, which every `up` goes through.)"""
from __future__ import annotations

import json
import os
from pathlib import Path
import stat
import sys

import pytest
from svc_helpers import REPO

sys.path.insert(0, str(REPO / "deploy" / "netns"))
import netns_cluster as N  # noqa: E402


def _mode(path: Path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


def test_the_working_directory_is_private_and_unpredictable():
    a, b = N.NetnsCluster("dqtest"), N.NetnsCluster("dqtest")
    try:
        assert a.workdir != b.workdir  # was /tmp/<prefix>-netns for every cluster
        assert _mode(a.workdir) == 0o700
        assert len(str(a.workdir)) < 40  # Ray's unix sockets live under it
    finally:
        os.rmdir(a.workdir)
        os.rmdir(b.workdir)


def test_the_token_goes_to_a_0600_file_and_never_into_the_state(tmp_path):
    cluster = N.NetnsCluster("dqtest", workdir=tmp_path / "w")
    cluster.workdir.mkdir(mode=0o700)
    env = cluster.auth_env({"RAY_AUTH_TOKEN": "s3cret-value", "PATH": "/usr/bin"})
    token = Path(env["RAY_AUTH_TOKEN_PATH"])
    assert "RAY_AUTH_TOKEN" not in env and env["RAY_AUTH_MODE"] == "token"
    assert token.read_text() == "s3cret-value" and _mode(token) == 0o600
    cluster.env, cluster.subnet = env, N.ipaddress.ip_network("10.201.3.0/24")
    state = tmp_path / "state.json"
    N.write_state(state, cluster.state())
    assert _mode(state) == 0o600
    text = state.read_text()
    assert "s3cret-value" not in text
    assert json.loads(text)["env"] == {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token)}
    made = N.NetnsCluster("dqtest", workdir=tmp_path / "w2")
    made.workdir.mkdir(mode=0o700)
    generated = Path(made.auth_env({})["RAY_AUTH_TOKEN_PATH"])
    assert len(generated.read_text()) == 48 and _mode(generated) == 0o600


def test_a_planted_symlink_is_not_written_through(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("untouched")
    planted = tmp_path / "w" / "ray_auth_token"
    planted.parent.mkdir()
    planted.symlink_to(victim)
    cluster = N.NetnsCluster("dqtest", workdir=planted.parent)
    with pytest.raises(FileExistsError):
        cluster.auth_env({})
    assert victim.read_text() == "untouched"
    state = tmp_path / "state.json"
    state.symlink_to(victim)
    N.write_state(state, {"a": 1})  # replaces the link itself, never the file it points at
    assert victim.read_text() == "untouched" and not state.is_symlink() and _mode(state) == 0o600
