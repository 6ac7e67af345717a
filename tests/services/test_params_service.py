"""ParameterService over real gRPC on 127.0.0.1: versions, empty answers, epochs, auth,
health, message limits, and the non-blocking VariableClient."""
from __future__ import annotations

import threading
import time

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
import numpy as np
import pytest

from services.params.client import ParameterClient, VariableClient
from services.params.server import SERVICE_NAME, ParameterServer

pytestmark = pytest.mark.timeout(600)

# Deadlines and waits for what will happen: generous, a wait that succeeds returns as soon as
# it does, and a loaded machine may take many times longer than an idle one.
CALL_S = 60.0
WAIT_S = 120.0


def wait_for(predicate, what: str, show=lambda: "", timeout: float = WAIT_S, interval: float = 0.01):
    """predicate()'s first truthy value; on giving up, says what it waited for and show()."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout:g}s waiting for {what}; {show()}")
        time.sleep(interval)


def seen(vc) -> str:
    return f"fetches {vc.fetches}, errors {vc.errors}, version {vc.version}, last answer {vc.last!r:.300}"


def tree(value: float, n: int = 2):
    return {"params": {"rnn": {"kernel": np.full((n, 4, 3), value, np.float32)},
                       "q_head": {"bias": np.arange(n * 6, dtype=np.float32).reshape(n, 6) + value}}}


@pytest.fixture
def server():
    s = ParameterServer(token="secret")
    s.start()
    yield s
    s.stop()


def client(server, token="secret"):
    return ParameterClient(f"127.0.0.1:{server.port}", token=token, timeout=CALL_S)


def test_nothing_published_is_an_empty_answer(server):
    with client(server) as c:
        a = c.get()
    assert a.params is None and a.version == -1 and a.epoch == server.epoch


def test_newer_than_gets_parameters_or_an_empty_answer(server):
    server.publish(tree(1.0), 4, num_agents=2, shared=False, env_steps=512, grad_steps=4)
    with client(server) as c:
        a = c.get(-1, 0)
        assert a.version == 4 and a.num_agents == 2 and not a.shared and a.env_steps == 512
        np.testing.assert_array_equal(a.params["params"]["rnn"]["kernel"], tree(1.0)["params"]["rnn"]["kernel"])
        np.testing.assert_array_equal(a.params["params"]["q_head"]["bias"], tree(1.0)["params"]["q_head"]["bias"])
        same = c.get(4, a.epoch)
        assert same.params is None and same.version == 4
        server.publish(tree(2.0), 8, num_agents=2, shared=False)
        server.set_progress(env_steps=1024, grad_steps=9, finished=True)
        # Progress travels in empty answers too: pollers learn it without downloading parameters.
        newer = c.get(4, a.epoch)
        assert newer.version == 8 and newer.params["params"]["rnn"]["kernel"][0, 0, 0] == 2.0
        assert (newer.env_steps, newer.grad_steps, newer.finished) == (1024, 9, True)
        empty = c.get(8, a.epoch)
        assert empty.params is None and (empty.env_steps, empty.finished) == (1024, True)


def test_another_epoch_always_gets_parameters(server):
    """A learner restarted from a checkpoint may publish lower versions than a caller holds."""
    server.publish(tree(3.0), 2, num_agents=2, shared=False)
    with client(server) as c:
        a = c.get(newer_than=100, epoch=server.epoch + 1)
    assert a.params is not None and a.version == 2


def test_wrong_or_missing_token_is_unauthenticated(server):
    server.publish(tree(1.0), 1, num_agents=2, shared=False)
    for token in ("wrong", None):
        with client(server, token=token) as c, pytest.raises(grpc.RpcError) as err:
            c.get()
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED


def test_health_needs_no_token(server):
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as ch:
        stub = health_pb2_grpc.HealthStub(ch)
        for name in ("", SERVICE_NAME):
            r = stub.Check(health_pb2.HealthCheckRequest(service=name), timeout=CALL_S)
            assert r.status == health_pb2.HealthCheckResponse.SERVING


def test_parameters_above_the_message_limit_are_refused_at_publish():
    s = ParameterServer(max_message_bytes=1 << 16)
    s.start()
    try:
        with pytest.raises(ValueError, match="message limit"):
            s.publish({"w": np.zeros((1 << 15,), np.float32)}, 1, num_agents=1, shared=True)
        s.publish({"w": np.zeros((1 << 10,), np.float32)}, 2, num_agents=1, shared=True)
        with ParameterClient(f"127.0.0.1:{s.port}", max_message_bytes=1 << 16, timeout=CALL_S) as c:
            assert c.get().version == 2
    finally:
        s.stop()


def test_large_parameters_pass_the_raised_limit(server):
    """The paper's agents are ~2M parameters each: well above gRPC's 4 MiB default."""
    big = {"w": np.random.default_rng(0).standard_normal((2, 1_500_000)).astype(np.float32)}
    server.publish(big, 1, num_agents=2, shared=False)
    with client(server) as c:
        np.testing.assert_array_equal(c.get().params["w"], big["w"])


def test_refuses_to_bind_beyond_loopback_without_a_token():
    with pytest.raises(PermissionError):
        ParameterServer(host="0.0.0.0")


def test_variable_client_fetches_in_the_background_one_at_a_time(server):
    server.publish(tree(1.0), 1, num_agents=2, shared=False)
    release, entered = threading.Event(), threading.Event()
    original = server._get

    def slow_get(request, context):
        entered.set()
        release.wait(WAIT_S)  # held until the test releases it (bounded only in case it fails)
        return original(request, context)

    server._get = slow_get  # the handler looks the method up per call
    # The fetch is held by the server for as long as the test takes: its deadline must outlast that.
    vc = VariableClient(lambda: f"127.0.0.1:{server.port}", token="secret", timeout=WAIT_S + CALL_S)
    try:
        assert vc.request() is True
        # In flight for certain only once the server holds it: on a loaded machine (ci13) the
        # first fetch failed before it got there and a second one rightly started.
        wait_for(lambda: entered.is_set() or (not vc._in_flight and vc.request() and False),
                 "the fetch to reach the server", lambda: f"client errors {vc.errors}")
        assert vc.request() is False, "a second fetch must not start while one is in flight"
        assert vc.take() is None, "take() must not wait for the fetch"
        release.set()
        fresh = wait_for(vc.take, "the released fetch's parameters", lambda: seen(vc))
        assert fresh.version == 1
        assert vc.take() is None
        server._get = original
        # Wait for the fetch to be over (not in flight), then for the next one to finish:
        # no newer version, so it brings nothing to take. (The count is read before the next
        # fetch starts: the finished one has counted itself before handing over its answer.)
        fetches = vc.fetches
        wait_for(vc.request, "the finished fetch to free the slot", lambda: seen(vc))
        wait_for(lambda: vc.fetches > fetches or vc.errors, "the next fetch to finish", lambda: seen(vc))
        assert vc.errors == 0 and vc.last.params is None, seen(vc)
        assert vc.take() is None, "no newer version: nothing to take"
    finally:
        release.set()
        vc.close()


def test_variable_client_finds_a_restarted_server_through_resolve():
    first = ParameterServer(token="t")
    first.start()
    first.publish(tree(1.0), 5, num_agents=2, shared=False)
    address = {"now": f"127.0.0.1:{first.port}"}
    vc = VariableClient(lambda: address["now"], token="t", timeout=CALL_S)
    try:
        assert vc.fetch().version == 5
        first.stop()
        second = ParameterServer(token="t")  # another port, another epoch, a lower version
        second.start()
        second.publish(tree(7.0), 3, num_agents=2, shared=False)
        address["now"] = f"127.0.0.1:{second.port}"

        def poll():
            vc.request()
            time.sleep(0.1)
            return vc.take()

        fresh = wait_for(poll, "parameters from the restarted server", lambda: seen(vc))
        assert fresh.version == 3 and fresh.epoch == second.epoch
        assert fresh.params["params"]["rnn"]["kernel"][0, 0, 0] == 7.0
        assert vc.errors >= 1
        second.stop()
    finally:
        vc.close()
