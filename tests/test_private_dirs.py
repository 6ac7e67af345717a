"""Per-user private directories and exclusive temporary files (decadqn_files)."""
import os
import stat

import pytest

from decadqn_files.atomic import open_exclusive, write_atomic
from decadqn_files.private import private_dir, resolve_compile_cache
from services.roles.role_base import jax_env


def test_the_default_compile_cache_is_private_to_the_user(tmp_path, monkeypatch):
    monkeypatch.delenv("DECADQN_COMPILE_CACHE", raising=False)  # the test session's own cache
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    env = jax_env(1, "user")
    path = env["JAX_COMPILATION_CACHE_DIR"]
    assert path == str(tmp_path / "cache" / "decadqn" / "jax")
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o700
    assert "JAX_COMPILATION_CACHE_DIR" not in jax_env(1, "")
    assert resolve_compile_cache(str(tmp_path / "team")) == str(tmp_path / "team")


def test_one_compile_cache_for_every_process_of_a_session(tmp_path, monkeypatch):
    monkeypatch.setenv("DECADQN_COMPILE_CACHE", str(tmp_path / "session-cache"))
    monkeypatch.setenv("DECADQN_COMPILE_CACHE_MIN_SECS", "0")
    env = jax_env(1, "user")
    assert env["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "session-cache")
    assert stat.S_IMODE(os.stat(tmp_path / "session-cache").st_mode) == 0o700
    assert env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "0.0"
    assert jax_env(1, str(tmp_path / "team"))["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "team")
    monkeypatch.delenv("DECADQN_COMPILE_CACHE_MIN_SECS")
    assert jax_env(1, "user")["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "1.0"
    monkeypatch.setenv("DECADQN_COMPILE_CACHE_MIN_SECS", "soon")
    with pytest.raises(ValueError, match="DECADQN_COMPILE_CACHE_MIN_SECS"):
        jax_env(1, "user")


def test_a_private_dir_refuses_a_symlink_or_another_owner_and_closes_a_wide_one(tmp_path):
    target = tmp_path / "elsewhere"
    target.mkdir()
    (tmp_path / "link").symlink_to(target)
    with pytest.raises(PermissionError, match="symlink"):
        private_dir(tmp_path / "link")
    wide = tmp_path / "wide"
    wide.mkdir(mode=0o777)
    os.chmod(wide, 0o777)
    assert stat.S_IMODE(os.stat(private_dir(wide)).st_mode) == 0o700
    if os.getuid() == 0:  # only root can hand a directory to another user
        theirs = tmp_path / "theirs"
        theirs.mkdir()
        os.chown(theirs, 65534, 65534)
        with pytest.raises(PermissionError, match="belongs to uid 65534"):
            private_dir(theirs)


def test_temporary_files_are_opened_exclusively_and_never_through_a_symlink(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("keep me")
    planted = tmp_path / "planted"
    planted.symlink_to(victim)
    with pytest.raises(FileExistsError):
        with open_exclusive(planted) as f:
            f.write(b"overwritten")
    assert victim.read_text() == "keep me"
    out = write_atomic(tmp_path / "token", "secret\n", mode=0o600)
    assert out.read_text() == "secret\n" and stat.S_IMODE(out.stat().st_mode) == 0o600


def test_a_shared_discovery_dir_is_sticky_and_never_a_symlink(tmp_path):
    from decadqn_files.private import shared_dir

    made = shared_dir(tmp_path / "decadqn" / "prometheus_sd")
    for d in (made, made.parent):
        mode = os.stat(d).st_mode
        assert mode & stat.S_ISVTX and stat.S_IMODE(mode) == 0o1777, oct(mode)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (tmp_path / "planted").symlink_to(elsewhere)
    with pytest.raises(PermissionError, match="symlink"):
        shared_dir(tmp_path / "planted")
    if os.getuid() == 0:
        theirs = tmp_path / "theirs"
        theirs.mkdir()
        os.chmod(theirs, 0o777)
        os.chown(theirs, 65534, 65534)
        with pytest.raises(PermissionError, match="not sticky"):
            shared_dir(theirs)
        os.chmod(theirs, 0o1777)
        assert shared_dir(theirs) == theirs
