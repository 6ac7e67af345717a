"""The wheel works on its own: built from this checkout, installed into a fresh virtual
environment and run from an empty directory, with no source tree on its path, it finds its
presets, problem files and protos (package data). The fresh environment takes the pinned
dependencies (constraints.txt, what `make install` put in the test's own environment) from
the test's site-packages instead of installing them again, and `pip check` confirms that
they satisfy every requirement the wheel declares."""
from __future__ import annotations

import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import sysconfig

import pytest

# pip builds and installs the wheel (a module fixture); the installed commands run in their own processes.
pytestmark = [pytest.mark.slow, pytest.mark.subprocess, pytest.mark.timeout(900)]

REPO = Path(__file__).resolve().parents[1]


def _run(args: list, cwd: Path, env: dict, timeout: float) -> subprocess.CompletedProcess:
    done = subprocess.run([str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, f"{args}\nstdout:\n{done.stdout[-3000:]}\nstderr:\n{done.stderr[-3000:]}"
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(venv bin directory, environment): the wheel installed into a fresh venv."""
    root = tmp_path_factory.mktemp("wheel")
    # Nothing of this checkout may leak in through the environment.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    # Built from a copy of the checkout's own files (tracked and not ignored), so that neither
    # a stale build/ of the checkout nor the build's own output touches the checkout; with this
    # venv's setuptools (no build isolation: nothing to download).
    src = root / "src"
    files = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                           capture_output=True, check=True).stdout.decode().split("\0")
    for name in filter(None, files):
        if (REPO / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, src / name)
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", root / "dist",
          src], src, env, 300)
    (wheel,) = (root / "dist").glob("decadqn-*.whl")
    venv = root / "venv"
    _run([sys.executable, "-m", "venv", "--without-pip", venv], root, env, 120)
    bin_ = venv / "bin"
    # A path line in a .pth file puts the dependencies on sys.path after the venv's own
    # site-packages (where the wheel goes); the test environment's own .pth files, among them
    # this checkout's editable install, are not processed from there.
    purelib = subprocess.run([bin_ / "python", "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             capture_output=True, text=True, check=True).stdout.strip()
    Path(purelib, "_test_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    _run([sys.executable, "-m", "pip", "--python", bin_ / "python", "install", "-q", "--no-deps", wheel], root, env,
         300)
    _run([sys.executable, "-m", "pip", "--python", bin_ / "python", "check"], root, env, 120)
    return bin_, env, wheel


def test_the_wheel_carries_its_data(installed):
    import zipfile

    _, _, wheel = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ("decadqn_core/_shipped/configs/smoke/matrix_climb.yaml",
              "decadqn_core/_shipped/configs/paper/smax_3m.yaml",
              "decadqn_core/_shipped/configs/sweeps/ci.yaml",
              "decadqn_core/_shipped/proto/decadqn/v1/replay.proto",
              "decadqn_core/tabular/problems/dectiger.dpomdp",
              "decadqn_core/tabular/problems/NOTICE.md",
              "services/proto_gen/decadqn/v1/replay_pb2.py",
              "decadqn_files/atomic.py", "services/launch/driver.py", "services/roles/ray_roles.py",
              "services/rpc/grpc_common.py", "services/observe/metrics.py"):
        assert f in names, f
    # Every preset and proto of the repository, and nothing else under _shipped.
    ours = {f"decadqn_core/_shipped/{p.relative_to(REPO)}" for d in ("configs", "proto")
            for p in (REPO / d).rglob("*") if p.suffix in (".yaml", ".proto")}
    assert ours == {n for n in names if n.startswith("decadqn_core/_shipped/")}


def test_installed_commands_run_from_an_empty_directory(installed, tmp_path):
    bin_, env, _ = installed
    empty = tmp_path / "empty"
    empty.mkdir()

    where = _run([bin_ / "python", "-c", "import decadqn_core, decadqn_core.shipped as s; "
                  "print(decadqn_core.__file__); print(s.directory('configs')); print(s.directory('proto'))"],
                 empty, env, 60).stdout.split()
    assert all(str(bin_.parent) in w and "_shipped" in w for w in where[1:]), where
    assert str(REPO) not in where[0], where

    params = json.loads(_run([bin_ / "decadqn", "params", "--env", "cramped_room", "--json"], empty, env, 300).stdout)
    from decadqn_core import config as C
    from decadqn_core import presets
    from decadqn_core.networks.param_table import count_params

    assert params == json.loads(json.dumps(count_params(C.load(presets.resolve("cramped_room")))))

    tab = json.loads(_run([bin_ / "decadqn", "tabular", "dectiger", "--horizon", "2", "--json"],
                          empty, env, 120).stdout)
    assert tab["best_value"] == pytest.approx(-4.0, abs=1e-9) and tab["certified"]

    runs = tmp_path / "runs"
    _run([bin_ / "decadqn", "train", "--mode", "fused", "--config", "smoke/matrix_climb",
          "--set", "train.total_timesteps=2048", "--set", "train.test_interval=1024", "--set", f"run.run_dir={runs}",
          "--set", "run.progress_bar=false"], empty, env, 600)
    (summary,) = runs.glob("*/summary.json")
    s = json.loads(summary.read_text())
    assert s["env_steps"] == 2048 and s["final_test_return"] is not None, s
    assert not list(empty.iterdir()), "the run wrote into the working directory"
