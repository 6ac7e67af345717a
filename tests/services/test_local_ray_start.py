"""ray.init of a local run on a loaded machine: Ray gives a new node's raylet a fixed 30 s to
register, and past that ray.init raises "The current node timed out during startup" (fresh-clone
run N5: the role-restart tests' in-process Ray). `init_local_ray` starts the node again after
stopping what the failed try left running; any other error is raised at once. Ray's own
start is stood in for by a function that spawns a process named like a raylet and raises as
Ray does: a real node cannot be made to time out on purpose."""
from __future__ import annotations

import subprocess
import sys

import pytest
import ray

from services.launch import run_local

TIMEOUT = Exception("The current node timed out during startup. This could happen because some of the raylet "
                    "failed to startup or the GCS has become overloaded.")


class StandIn:
    """ray.init that fails `failures` times as a timed-out node start does, leaving a
    raylet-named process behind each time, then succeeds."""

    def __init__(self, failures: int, error: Exception = TIMEOUT):
        self.failures, self.error = failures, error
        self.calls: list[dict] = []
        self.left: list[subprocess.Popen] = []

    def __call__(self, **kwargs):
        self.calls.append(kwargs)
        if len(self.calls) <= self.failures:
            self.left.append(subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)",
                                               "/tmp/session/raylet"]))
            raise self.error


@pytest.fixture
def stand_in(monkeypatch):
    made = []

    def make(*args, **kwargs):
        s = StandIn(*args, **kwargs)
        monkeypatch.setattr(ray, "init", s)
        monkeypatch.setattr(ray, "shutdown", lambda: None)
        made.append(s)
        return s

    yield make
    for s in made:
        for p in s.left:
            p.kill()
            p.wait()


def test_a_node_that_timed_out_is_started_again_and_its_leftovers_stopped(stand_in):
    s = stand_in(failures=2)
    run_local.init_local_ray(num_cpus=2, namespace="n")
    assert s.calls == [{"address": "local", "num_cpus": 2, "namespace": "n"}] * 3
    # Each failed try's raylet stand-in was stopped before the next try.
    assert [p.wait(timeout=30) is not None for p in s.left] == [True, True]


def test_it_gives_up_after_its_tries_with_rays_error(stand_in):
    s = stand_in(failures=5)
    with pytest.raises(Exception, match="timed out during startup"):
        run_local.init_local_ray(tries=3, num_cpus=1)
    assert len(s.calls) == 3


def test_any_other_error_is_raised_at_once(stand_in):
    s = stand_in(failures=1, error=ValueError("When connecting to an existing cluster, num_cpus must not be provided"))
    with pytest.raises(ValueError, match="num_cpus"):
        run_local.init_local_ray(num_cpus=1)
    assert len(s.calls) == 1


def test_a_local_sweep_starts_its_node_again_too(stand_in, tmp_path, monkeypatch):
    """A sweep on this machine (no address) started its Ray with one ray.init: a loaded machine's
    missed registration ended the sweep before any run."""
    from services.launch import sweep as S

    s = stand_in(failures=1)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "cluster_resources", lambda: (_ for _ in ()).throw(RuntimeError("stop here")))
    sc = S.SweepConfig(name="t", algorithms=("vdn",), seeds=(0,), environments={}, out=str(tmp_path))
    runs = [S.PlannedRun(key="e/vdn/seed0", environment="e", algorithm="vdn", seed=0, path=tmp_path / "e",
                         config={}, label="e")]
    with pytest.raises(RuntimeError, match="stop here"):
        S.run_sweep(sc, runs, local_cpus=2)
    assert s.calls == [{"address": None, "log_to_driver": True, "num_cpus": 2}] * 2
