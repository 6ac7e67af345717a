"""The client against a real server: backpressure, reconnects, specs, and interoperation
with a plain client built from the generated stubs."""
import signal
import threading
import time

import grpc
import numpy as np
import pytest

from replaytest_utils import SMALL, ServerProcess, batch_of, check_batch, free_port, make_sequence, spec_file
from services.proto_gen.decadqn.v1 import replay_pb2, replay_pb2_grpc
from services.replay.client import ReplayClient, make_insert_request
from services.replay.spec import TableSpec
from services.replay.tensors import fill_map, from_map

pytestmark = pytest.mark.timeout(90)


def test_writer_blocks_at_its_in_flight_bound_and_resumes(tmp_path):
    # Inserts stop being admitted 5 sequences ahead of the samples (spi 1, error_buffer 4).
    args = ("--spec", spec_file(tmp_path, SMALL), "--samples-per-insert", "1", "--error-buffer", "4",
            "--log-level", "WARNING")
    with ServerProcess(*args) as server, ReplayClient(server.target, timeout=30) as client:
        one = len(make_insert_request(batch_of([0], SMALL), "replay", None, 30.0))
        limit = 3 * one
        writer = client.writer(batch_sequences=1, max_in_flight_bytes=limit)
        done = threading.Event()

        def produce():
            for uid in range(20):
                writer.append(make_sequence(uid, SMALL))
            done.set()

        producer = threading.Thread(target=produce)
        producer.start()
        peak = 0
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            peak = max(peak, writer.in_flight_bytes)
            time.sleep(0.005)
        assert not done.is_set(), "append did not block while the server held inserts back"
        assert writer.acked_sequences == 5 and peak <= limit
        for _ in range(15):
            client.sample_batch(1)
            peak = max(peak, writer.in_flight_bytes)
        producer.join(10)
        writer.close()
        assert done.is_set() and writer.acked_sequences == 20 and peak <= limit
        assert client.info().inserts == 20


def test_writer_and_calls_survive_a_server_restart(tmp_path):
    port = free_port()
    args = ("--spec", spec_file(tmp_path, SMALL), "--checkpoint-dir", str(tmp_path / "ck"), "--log-level", "WARNING")
    server = ServerProcess(*args, port=port)
    client = ReplayClient(server.target, timeout=10, retries=12)
    writer = client.writer(batch_sequences=2)
    for uid in range(10):
        writer.append(make_sequence(uid, SMALL))
    writer.flush()
    started = time.monotonic()
    assert server.stop(signal.SIGTERM) == 0                  # checkpoints the 10 acknowledged sequences
    assert time.monotonic() - started < 4, "shutdown waited out the grace period for an idle stream"

    result = {}
    info_thread = threading.Thread(target=lambda: result.update(info=client.info()))
    info_thread.start()                                      # retried with backoff while the server is down
    time.sleep(0.5)
    with ServerProcess(*args, port=port):
        for uid in range(10, 20):
            writer.append(make_sequence(uid, SMALL))
        writer.close()                                       # reconnected and resent what was not acked
        info_thread.join(20)
        assert result["info"].inserts >= 10
        info = client.info()
        assert info.inserts == 20 and writer.acked_sequences == 20
        batch = client.sample_batch(20)
        assert sorted(check_batch(batch)) == list(range(20))  # all distinct: nothing stored twice here
    client.close()


def test_first_insert_sets_the_spec_and_later_ones_must_match(tmp_path):
    with ServerProcess("--log-level", "WARNING", "--table", "a") as server, \
            ReplayClient(server.target, table="a", timeout=5) as client:
        assert client.spec() is None
        client.insert(batch_of([1, 2], SMALL))               # no spec sent: inferred, without bounds
        inferred = client.spec()
        assert inferred.names == tuple(sorted(SMALL.names))
        assert inferred["action"].high is None and inferred["obs"].shape == SMALL["obs"].shape
        bad = batch_of([3], SMALL)
        bad["obs"] = np.zeros((1, 7), np.uint8)
        with pytest.raises(grpc.RpcError) as err:
            client.insert(bad)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "obs" in err.value.details()
        with pytest.raises(grpc.RpcError) as err:            # a different explicit spec is refused
            client.insert(batch_of([4], SMALL), spec=SMALL)
        assert "differs" in err.value.details()
        assert client.info().size == 2

    with ServerProcess("--log-level", "WARNING") as server, ReplayClient(server.target, timeout=5) as client:
        with client.writer(spec=SMALL) as writer:            # a writer's spec is adopted, bounds included
            writer.append(make_sequence(1, SMALL))
        assert client.spec() == SMALL
        bad = make_sequence(2, SMALL)
        bad["action"] = bad["action"] + 6
        with pytest.raises(grpc.RpcError) as err:
            client.insert([bad])
        assert "action" in err.value.details() and "outside [0, 6)" in err.value.details()


def test_plain_generated_stub_client_interoperates(tmp_path):
    """Any gRPC client built from replay.proto works: protobuf-encoded requests in, protobuf-
    decodable responses out."""
    with ServerProcess("--spec", spec_file(tmp_path, SMALL), "--log-level", "WARNING") as server:
        channel = grpc.insecure_channel(server.target)
        stub = replay_pb2_grpc.ReplayServiceStub(channel)
        requests = []
        for start in (0, 3):
            msg = replay_pb2.InsertRequest(table="replay")
            fill_map(msg.fields, batch_of(range(start, start + 3), SMALL))
            requests.append(msg)
        acks = list(stub.Insert(iter(requests), timeout=10))
        assert [(a.first_key, a.count) for a in acks] == [(0, 3), (3, 3)]
        (response,) = list(stub.Sample(replay_pb2.SampleRequest(table="replay", batch_size=6, num_batches=1),
                                       timeout=10))
        assert response.table_size == 6 and sorted(response.keys) == list(range(6))
        assert sorted(check_batch(from_map(response.fields))) == list(range(6))
        info = stub.Info(replay_pb2.InfoRequest(), timeout=5).tables[0]
        assert TableSpec.from_proto(info.spec) == SMALL and info.inserts == 6
        with pytest.raises(grpc.RpcError) as err:
            stub.Checkpoint(replay_pb2.CheckpointRequest(), timeout=5)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION  # started without --checkpoint-dir
        channel.close()
