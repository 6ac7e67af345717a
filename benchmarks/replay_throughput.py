"""Replay service throughput vs raw gRPC on loopback, OvercookedV2 `paper` sequences (~112 KB).

    .venv/bin/python benchmarks/replay_throughput.py

Two servers, each in its own process: the replay service (`decadqn replay`) and a trivial
gRPC service that moves opaque bytes (a sink acknowledging each message, a source
streaming one prebuilt message). The raw service gets messages of exactly the size the
replay RPCs put on the wire, so the ratio is what validation, ring buffers, sampling and
numpy <-> protobuf conversion cost on top of gRPC itself. The same client process drives
both, one after the other, each phase repeated and the best run kept (the machine is shared).
"""
from __future__ import annotations

import argparse
from concurrent import futures
import os
import platform
import subprocess
import sys
import time

import grpc
import numpy as np

from services.replay.client import ReplayClient, make_insert_request, stack
from services.replay.messages import encode_sample
from services.replay.spec import overcooked_paper_spec
from services.rpc import grpc_common

_SINK, _SOURCE = "/bench.Raw/Sink", "/bench.Raw/Source"


# -- the raw service -----------------------------------------------------------------
def serve_raw() -> int:
    payload = {"bytes": b""}

    def sink(requests, _context):
        for _message in requests:
            yield b"k"

    def source(request, _context):
        size, count = (int(x) for x in request.decode().split())
        if len(payload["bytes"]) != size:
            payload["bytes"] = np.random.default_rng(0).bytes(size)
        for _ in range(count):
            yield payload["bytes"]

    handler = grpc.method_handlers_generic_handler("bench.Raw", {
        "Sink": grpc.stream_stream_rpc_method_handler(sink),
        "Source": grpc.unary_stream_rpc_method_handler(source),
    })
    server = grpc.server(futures.ThreadPoolExecutor(8), options=grpc_common.channel_options())
    server.add_generic_rpc_handlers((handler,))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    print(f"raw serving on 127.0.0.1:{port}", flush=True)
    server.wait_for_termination()
    return 0


def _spawn(argv: list[str], marker: str) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, *argv], stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith(marker):
            return proc, line.split()[3]
    proc.kill()
    raise RuntimeError(f"{argv} did not report '{marker}'")


# -- measurements --------------------------------------------------------------------
def _sequences(n: int) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(0)
    spec = overcooked_paper_spec()
    out = []
    for i in range(n):
        seq = {}
        for f in spec.fields:
            if f.dtype == "bool":
                seq[f.name] = rng.integers(0, 2, f.shape).astype(bool)
            elif f.name == "action":
                seq[f.name] = rng.integers(0, 6, f.shape, dtype=np.int32)
            elif f.name == "param_version":
                seq[f.name] = np.asarray(i, f.np_dtype)
            elif f.dtype == "float32":
                seq[f.name] = rng.standard_normal(f.shape, dtype=np.float32)
            else:
                seq[f.name] = rng.integers(0, 8, f.shape, dtype=np.uint8)
        out.append(seq)
    return out


def replay_insert(client: ReplayClient, batches: list[dict], total_requests: int) -> float:
    start = time.perf_counter()
    with client.writer(max_in_flight_bytes=32 << 20) as writer:
        for i in range(total_requests):
            writer.append_batch(batches[i % len(batches)])
    return time.perf_counter() - start


def raw_insert(channel: grpc.Channel, message: bytes, total_requests: int) -> float:
    sink = channel.stream_stream(_SINK)
    start = time.perf_counter()
    acks = sum(1 for _ in sink(iter([message] * total_requests), timeout=600))
    assert acks == total_requests
    return time.perf_counter() - start


def replay_sample(client: ReplayClient, batch_size: int, num_batches: int) -> tuple[float, int]:
    start = time.perf_counter()
    nbytes = 0
    with client.sample(batch_size, num_batches=num_batches, prefetch=4) as it:
        for batch in it:
            nbytes += sum(a.nbytes for a in batch.values())
    return time.perf_counter() - start, nbytes


def raw_sample(channel: grpc.Channel, size: int, num_batches: int) -> float:
    source = channel.unary_stream(_SOURCE)
    start = time.perf_counter()
    received = 0
    for message in source(f"{size} {num_batches}".encode(), timeout=600):
        received += len(message)
    assert received == size * num_batches
    return time.perf_counter() - start


def _report(title: str, sequences: int, seq_bytes: int, replay_s: list[float], raw_s: list[float]) -> None:
    print(title)
    for name, times in (("replay", replay_s), ("raw", raw_s)):
        best, median = min(times), float(np.median(times))
        print(f"  {name:<7} {sequences * seq_bytes / best / 1e6:8.1f} MB/s {sequences / best:8.0f} sequences/s"
              f"   (median {sequences * seq_bytes / median / 1e6:.1f} MB/s)")
    print(f"  replay / raw: best {min(raw_s) / min(replay_s):.2f}, median {np.median(raw_s) / np.median(replay_s):.2f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--serve-raw", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--insert-batch", type=int, default=16, help="sequences per insert request")
    p.add_argument("--insert-requests", type=int, default=200)
    p.add_argument("--sample-batch", type=int, default=128, help="sequences per sampled batch (paper: 128)")
    p.add_argument("--sample-batches", type=int, default=40)
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args(argv)
    if args.serve_raw:
        return serve_raw()

    load_at_start = os.getloadavg()[0]
    spec = overcooked_paper_spec()
    seq_bytes = spec.sequence_nbytes
    pool = _sequences(4 * args.insert_batch)
    batches = [stack(pool[i:i + args.insert_batch]) for i in range(0, len(pool), args.insert_batch)]
    insert_message = make_insert_request(batches[0], "replay", None, 30.0)

    replay_proc, replay_target = _spawn(
        ["-m", "services.replay.cli", "--port", "0", "--spec", "overcooked-paper", "--max-size", "10000",
         "--min-size", str(args.sample_batch), "--log-level", "WARNING"], "replay serving on")
    raw_proc, raw_target = _spawn([__file__, "--serve-raw"], "raw serving on")
    try:
        client = ReplayClient(replay_target, timeout=60)
        raw = grpc_common.open_channel(raw_target)
        client.wait_ready()
        grpc.channel_ready_future(raw).result(timeout=30)
        # Warm up both paths (connections, first allocations of the ring buffer pages).
        replay_insert(client, batches, 20)
        raw_insert(raw, insert_message, 20)
        # Alternate the two so that load from elsewhere on the machine hits both alike.
        ins_replay, ins_raw = [], []
        for _ in range(args.repeats):
            ins_replay.append(replay_insert(client, batches, args.insert_requests))
            ins_raw.append(raw_insert(raw, insert_message, args.insert_requests))

        batch = client.sample_batch(args.sample_batch, with_keys=True)
        keys = batch.pop("_key")
        # What the server puts on the wire for one batch, for the raw source to match.
        sample_message_size = len(encode_sample(
            [(name, a.dtype.name, a.shape, [a.tobytes()], a.nbytes) for name, a in batch.items()], keys, 10_000))
        replay_sample(client, args.sample_batch, 5)
        raw_sample(raw, sample_message_size, 5)
        smp_replay, smp_raw = [], []
        for _ in range(args.repeats):
            seconds, nbytes = replay_sample(client, args.sample_batch, args.sample_batches)
            assert nbytes == args.sample_batches * args.sample_batch * seq_bytes, nbytes
            smp_replay.append(seconds)
            smp_raw.append(raw_sample(raw, sample_message_size, args.sample_batches))
        info = client.info()
    finally:
        replay_proc.terminate()
        raw_proc.terminate()
        replay_proc.wait(30)
        raw_proc.wait(30)

    n_ins = args.insert_requests * args.insert_batch
    n_smp = args.sample_batches * args.sample_batch
    print(f"python {platform.python_version()}, grpcio {grpc.__version__}, numpy {np.__version__}, "
          f"{os.cpu_count()} CPUs, load average {load_at_start:.1f} at start, {os.getloadavg()[0]:.1f} at end")
    print(f"sequence: OvercookedV2 paper preset, {seq_bytes} bytes ({seq_bytes / 1024:.1f} KiB); "
          f"best and median of {args.repeats} alternating runs")
    _report(f"insert: {args.insert_requests} requests x {args.insert_batch} sequences "
            f"({len(insert_message) / 1e6:.2f} MB on the wire each)", n_ins, seq_bytes, ins_replay, ins_raw)
    _report(f"sample: {args.sample_batches} batches x {args.sample_batch} sequences "
            f"({sample_message_size / 1e6:.2f} MB on the wire each)", n_smp, seq_bytes, smp_replay, smp_raw)
    print(f"server after the run: size {info.size}, inserts {info.inserts}, samples {info.samples}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
