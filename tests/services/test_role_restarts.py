"""The driver acts on dead roles (real Ray, no JAX): a role Ray gave up on fails the run
with its last error, a crash loop fails it after the windowed restart limit, and the
registry's state survives the registry's own restart."""
from __future__ import annotations

import os
import sys
import time

import pytest
import ray

from services.launch.driver import Poller, RestartWatch, RoleFailed
from services.rpc.addresses import Registry

# Ray's workers cannot import this test module: ship its classes by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

pytestmark = [pytest.mark.timeout(600), pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")]


@pytest.fixture(scope="module")
def ray_local():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=128 << 20)
    yield
    ray.shutdown()


class Failing:
    def __init__(self, registry, name):
        ray.get(registry.started.remote(name))
        raise RuntimeError(f"{name}: cannot start (the error the driver must show)")

    def poll(self):
        return {"status": {}, "data": None}


class Crashing:
    """Dies with its process at every start, as a segfault or the OOM killer would."""

    def __init__(self, registry, name):
        ray.get(registry.started.remote(name))
        os._exit(1)

    def poll(self):
        return {"status": {}, "data": None}


def _poll_until_failed(poller: Poller, limit_s: float = 120) -> str:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        try:
            poller.collect()
        except RoleFailed as err:
            return str(err)
        time.sleep(0.2)
    raise AssertionError(f"{poller.name}: no RoleFailed within {limit_s}s; failures {poller.failures}, "
                         f"last error {poller.last_error!r}")


@pytest.mark.ray  # ray_local: ray.init in this process
def test_a_role_ray_will_not_restart_fails_the_run_with_its_error(ray_local):
    """Before: Poller logged the RayActorError and polled the dead actor for ever."""
    reg = ray.remote(Registry).options(namespace="restarts-a", name="reg-a").remote()
    actor = ray.remote(Failing).options(max_restarts=0).remote(reg, "learner")
    message = _poll_until_failed(Poller("learner", actor))
    assert "learner is dead" in message and "cannot start (the error the driver must show)" in message


@pytest.mark.ray
def test_a_crash_loop_fails_after_the_windowed_restart_limit(ray_local):
    """Before: max_restarts=-1 restarted it for ever and the driver never noticed."""
    reg = ray.remote(Registry).options(namespace="restarts-b", name="reg-b").remote()
    actor = ray.remote(Crashing).options(max_restarts=-1).remote(reg, "actor0")  # noqa: F841 - held, or Ray ends it
    watch = RestartWatch(limit=3, window_s=600)
    deadline = time.monotonic() + 180
    while True:
        over = watch.update(ray.get(reg.starts.remote(), timeout=60), time.monotonic())
        if over:
            break
        assert time.monotonic() < deadline, f"starts seen: {ray.get(reg.starts.remote())}"
        time.sleep(0.2)
    assert over[0][0] == "actor0" and over[0][1] > 3


def test_restarts_outside_the_window_do_not_count():
    watch = RestartWatch(limit=2, window_s=10)
    assert watch.update({"actor0": 1}, 0) == []
    assert watch.update({"actor0": 3}, 1) == []          # 2 restarts within the window: at the limit
    assert watch.update({"actor0": 4}, 5) == [("actor0", 3)]
    assert watch.update({"actor0": 4}, 12) == []          # the first two left the window
    assert RestartWatch(limit=-1, window_s=10).update({"a": 100}, 0) == []


@pytest.mark.ray
def test_a_restarted_registry_keeps_addresses_starts_and_the_budget(ray_local, tmp_path):
    path = str(tmp_path / "registry.json")
    reg = ray.remote(Registry).options(namespace="restarts-c", name="reg-c", max_restarts=-1).remote(path)
    ray.get(reg.init_claims.remote(10))
    ray.get(reg.set.remote("replay", "10.0.0.1:5000"))
    ray.get(reg.started.remote("actor0"))
    assert ray.get(reg.claim.remote(4, 100)) == 10
    pid = ray.get(reg.__ray_call__.remote(lambda self: os.getpid()))
    os.kill(pid, 9)
    deadline = time.monotonic() + 120
    while True:
        try:
            if ray.get(reg.__ray_call__.remote(lambda self: os.getpid()), timeout=30) != pid:
                break
        except ray.exceptions.RayActorError:
            pass
        assert time.monotonic() < deadline, "the registry did not come back"
        time.sleep(0.2)
    assert ray.get(reg.get.remote("replay")) == "10.0.0.1:5000"
    assert ray.get(reg.starts.remote()) == {"actor0": 1}
    assert ray.get(reg.claim.remote(4, 100)) == 14  # not "claims before replay registered its contents"
