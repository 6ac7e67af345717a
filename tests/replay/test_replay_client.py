"""The client against a real server: backpressure, reconnects, specs, and interoperation
with a plain client built from the generated stubs."""
import logging
import queue
import re
import signal
import threading

import grpc
import numpy as np
import pytest
from replaytest_utils import SMALL, ServerProcess, batch_of, check_batch, free_port, make_sequence, spec_file, wait_for

from services.proto_gen.decadqn.v1 import replay_pb2, replay_pb2_grpc
from services.replay.client import ReplayClient, make_insert_request
from services.replay.spec import TableSpec
from services.replay.tensors import fill_map, from_map

pytestmark = [pytest.mark.subprocess, pytest.mark.timeout(600)]  # replay server processes (ServerProcess)


def test_writer_blocks_at_its_in_flight_bound_and_resumes(tmp_path):
    # Inserts stop being admitted 5 sequences ahead of the samples (spi 1, error_buffer 4).
    args = ("--spec", spec_file(tmp_path, SMALL), "--samples-per-insert", "1", "--error-buffer", "4",
            "--log-level", "WARNING")
    # The server holds the 6th insert until a sample comes, however long that takes (its wait
    # and the writer's are bounded only by the client's generous timeout).
    with ServerProcess(*args) as server, ReplayClient(server.target, timeout=120) as client:
        one = len(make_insert_request(batch_of([0], SMALL), "replay", None, client.timeout))
        limit = 3 * one
        writer = client.writer(batch_sequences=1, max_in_flight_bytes=limit)
        done = threading.Event()
        peak = [0]

        def produce():
            for uid in range(20):
                writer.append(make_sequence(uid, SMALL))
                peak[0] = max(peak[0], writer.in_flight_bytes)
            done.set()

        producer = threading.Thread(target=produce)
        producer.start()
        # Held for good: 5 admitted, the next ones fill the in-flight bound, append blocks.
        wait_for(lambda: writer.acked_sequences >= 5 and writer.in_flight_bytes > limit - one,
                 what="5 acknowledged sequences and a full in-flight bound",
                 show=lambda: f"acked {writer.acked_sequences}, in flight {writer.in_flight_bytes} of {limit} bytes, "
                              f"producer done {done.is_set()}\n{server.tail()}")
        assert not done.is_set(), "append did not block while the server held inserts back"
        assert writer.acked_sequences == 5 and writer.in_flight_bytes <= limit and peak[0] <= limit
        for _ in range(15):
            client.sample_batch(1)
        producer.join(120)
        assert not producer.is_alive(), (f"the producer is still blocked after 15 samples: acked "
                                         f"{writer.acked_sequences}, in flight {writer.in_flight_bytes}\n"
                                         f"{server.tail()}")
        writer.close()
        assert done.is_set() and writer.acked_sequences == 20 and peak[0] <= limit
        assert client.info().inserts == 20


def test_writer_and_calls_survive_a_server_restart(tmp_path, caplog):
    port = free_port()
    args = ("--spec", spec_file(tmp_path, SMALL), "--checkpoint-dir", str(tmp_path / "ck"))
    # INFO: the server logs the signal and its final checkpoint, with timestamps.
    server = ServerProcess(*args, "--log-level", "INFO", port=port)
    # Enough retries (backoff capped at 5 s each) for a restart that takes a minute or more on a
    # loaded machine; the client's reconnects are what is tested, not how fast the server starts.
    client = ReplayClient(server.target, timeout=60, retries=60)
    writer = client.writer(batch_sequences=2)
    for uid in range(10):
        writer.append(make_sequence(uid, SMALL))
    writer.flush()
    # An idle Insert stream beside the writer's, to read the status it ends with: its one
    # request resends the writer's first (a duplicate, nothing stored).
    channel = grpc.insecure_channel(server.target)
    requests = queue.Queue()
    idle = channel.stream_stream("/decadqn.v1.ReplayService/Insert",
                                 response_deserializer=replay_pb2.InsertResponse.FromString)(iter(requests.get, None))
    requests.put(make_insert_request(batch_of([0, 1], SMALL), "replay", None, 60, (writer._numbering.writer_id, 1)))
    assert next(idle).duplicate
    assert server.stop(signal.SIGTERM) == 0                  # checkpoints the 10 acknowledged sequences
    signalled = [line for line in server.lines if "shutting down" in line]
    checkpointed = [line for line in server.lines
                    if re.search(r": table \S+: checkpoint .* in [\d.]+s$", line.rstrip())]
    assert signalled and checkpointed, server.output
    # The server ended the idle stream itself, so the shutdown did not wait out gRPC's grace
    # period for it: that ends it with "Cancelling all calls" instead.
    with pytest.raises(grpc.RpcError) as ended:
        next(idle)
    assert (ended.value.code(), ended.value.details()) == (grpc.StatusCode.UNAVAILABLE, "server shutting down"), \
        f"{ended.value!r}\n{server.output}"
    requests.put(None)
    channel.close()

    result = {}

    def info():
        try:
            result["info"] = client.info()
        except BaseException as err:  # checked below
            result["error"] = err

    caplog.set_level(logging.INFO, logger="services.rpc.grpc_common")
    info_thread = threading.Thread(target=info)
    info_thread.start()
    # Restart only once the call has failed against the stopped server and is retrying.
    wait_for(lambda: any("retrying after UNAVAILABLE" in r.getMessage() for r in caplog.records) or "error" in result,
             what="Info to be retried while the server is down", show=lambda: f"result: {result}")
    assert "error" not in result, result
    with ServerProcess(*args, "--log-level", "WARNING", port=port) as server:
        for uid in range(10, 20):
            writer.append(make_sequence(uid, SMALL))
        writer.close()                                       # reconnected and resent what was not acked
        info_thread.join(300)
        assert not info_thread.is_alive() and "info" in result, f"Info did not come back: {result}\n{server.tail()}"
        assert result["info"].inserts >= 10
        info = client.info()
        assert info.inserts == 20 and writer.acked_sequences == 20
        batch = client.sample_batch(20)
        assert sorted(check_batch(batch)) == list(range(20))  # all distinct: nothing stored twice here
    client.close()


def test_first_insert_sets_the_spec_and_later_ones_must_match(tmp_path):
    with ServerProcess("--log-level", "WARNING", "--table", "a") as server, \
            ReplayClient(server.target, table="a", timeout=60) as client:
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

    with ServerProcess("--log-level", "WARNING") as server, ReplayClient(server.target, timeout=60) as client:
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
        acks = list(stub.Insert(iter(requests), timeout=60))
        assert [(a.first_key, a.count) for a in acks] == [(0, 3), (3, 3)]
        (response,) = list(stub.Sample(replay_pb2.SampleRequest(table="replay", batch_size=6, num_batches=1),
                                       timeout=60))
        assert response.table_size == 6 and sorted(response.keys) == list(range(6))
        assert sorted(check_batch(from_map(response.fields))) == list(range(6))
        info = stub.Info(replay_pb2.InfoRequest(), timeout=60).tables[0]
        assert TableSpec.from_proto(info.spec) == SMALL and info.inserts == 6
        with pytest.raises(grpc.RpcError) as err:
            stub.Checkpoint(replay_pb2.CheckpointRequest(), timeout=60)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION  # started without --checkpoint-dir
        channel.close()
