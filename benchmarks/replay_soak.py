"""Soak test of the replay service under a run's load: a real server process, many writer
streams and a learner's samplers, for minutes.

    .venv/bin/python benchmarks/replay_soak.py                   # 10 minutes, 64 writers, 2 samplers
    .venv/bin/python benchmarks/replay_soak.py --duration 60     # the short setting

Writers run in several processes (threads of one process would measure its GIL, not the
server), each thread one ReplayWriter stream inserting one sequence per request and
waiting for its acknowledgement: the insert latency is that round trip. Samplers stream
batches of the learner's size. Reported: inserts/s, samples/s, p50/p99 insert and sample
latency (client side), the server's RSS after warm-up and at the end, errors, and whether
the table holds exactly the acknowledged inserts (no duplicate, none lost).

--acks memory,durable (the default) runs the soak once per way of acknowledging, one after
the other in one invocation, against the same server settings (checkpoints every
--checkpoint-interval s): `memory`, writers that keep nothing once acknowledged (before
durable acknowledgements); `durable`, writers that keep what no checkpoint holds yet, to
resend it to a restarted replay (--resend-bytes each, the back-pressure bound). Beside them,
the cost a write-ahead log would add to every acknowledgement: write + fsync of one
request's bytes to a file in the checkpoint directory's file system, measured alone.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
from pathlib import Path
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _sequence(spec, uid: int) -> dict:
    rng = np.random.default_rng(uid)
    seq = {}
    for f in spec.fields:
        if f.dtype == "bool":
            seq[f.name] = rng.integers(0, 2, f.shape).astype(bool)
        elif f.low is not None and f.high is not None:
            seq[f.name] = rng.integers(int(f.low), int(f.high), f.shape).astype(f.dtype)
        elif f.np_dtype.kind == "f":
            seq[f.name] = rng.standard_normal(f.shape).astype(f.dtype)
        else:
            seq[f.name] = rng.integers(0, 200, f.shape).astype(f.dtype)
    return seq


def _pin(cpus: set[int] | None) -> None:
    if cpus:
        os.sched_setaffinity(0, cpus)


def _cpus(text: str | None) -> set[int] | None:
    """"0" or "0,1" or "2-5": the CPUs a side of the benchmark may run on."""
    if not text:
        return None
    out = set()
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out |= set(range(int(lo), int(hi or lo) + 1))
    return out


def writer_process(target: str, spec_name: str, threads: int, first: int, deadline: float, rate: float,
                   out, cpus: set[int] | None = None, resend_bytes: int = 0) -> None:
    _pin(cpus)
    from services.replay.client import ReplayClient
    from services.replay.spec import overcooked_paper_spec

    spec = overcooked_paper_spec() if spec_name == "overcooked-paper" else None
    samples = [_sequence(spec, first + k) for k in range(4)]
    results = []

    def run(i: int) -> None:
        lat, acked, errors = [], 0, []
        try:
            client = ReplayClient(target, timeout=60, retries=12)
            with client.writer(batch_sequences=1, max_in_flight_bytes=1 << 30,
                               max_unconfirmed_bytes=resend_bytes, timeout=120) as w:
                k = 0
                next_at = time.perf_counter()
                while time.time() < deadline:
                    if rate > 0:  # paced as an actor is: a rollout's insert, then the next rollout
                        next_at += 1.0 / rate
                        time.sleep(max(0.0, next_at - time.perf_counter()))
                    t0 = time.perf_counter()
                    w.append(samples[k % len(samples)])
                    w.flush()
                    lat.append(time.perf_counter() - t0)
                    k += 1
                acked = w.acked_sequences
                dups = w.duplicates
        except Exception as err:  # noqa: BLE001 - counted and reported
            errors.append(repr(err)[:300])
            dups = 0
        results.append((np.asarray(lat, np.float32), acked, dups, errors))

    ts = [threading.Thread(target=run, args=(i,)) for i in range(threads)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    out.put(("writer", [(lat.tobytes(), acked, dups, errors) for lat, acked, dups, errors in results]))


def sampler_process(target: str, streams: int, batch: int, deadline: float, rate: float, out,
                    cpus: set[int] | None = None) -> None:
    _pin(cpus)
    from services.replay.client import ReplayClient

    results = []

    def run() -> None:
        lat, count, errors = [], 0, []
        try:
            client = ReplayClient(target, timeout=60, retries=12)
            with client.sample(batch, prefetch=1, timeout=float("inf")) as it:
                t0 = time.perf_counter()
                for _ in it:
                    now = time.perf_counter()
                    lat.append(now - t0)
                    count += 1
                    if time.time() >= deadline:
                        break
                    if rate > 0:  # a learner's pace: one batch per update
                        time.sleep(max(0.0, 1.0 / rate - (time.perf_counter() - now)))
                    t0 = time.perf_counter()
        except Exception as err:  # noqa: BLE001 - counted and reported
            errors.append(repr(err)[:300])
        results.append((np.asarray(lat, np.float32), count, errors))

    ts = [threading.Thread(target=run) for _ in range(streams)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    out.put(("sampler", [(lat.tobytes(), count, errors) for lat, count, errors in results]))


def _server_quantiles(metrics_url: str, name: str) -> dict:
    """p50/p99 (ms, bucket upper bounds) of one of the server's latency histograms: its
    own time per request, without the clients' and the transport's."""
    import urllib.request

    text = urllib.request.urlopen(metrics_url, timeout=30).read().decode()
    buckets = []
    for line in text.splitlines():
        if line.startswith(f"{name}_bucket{{"):
            le = line.split('le="', 1)[1].split('"', 1)[0]
            buckets.append((float("inf") if le == "+Inf" else float(le), float(line.rsplit(" ", 1)[1])))
    buckets.sort()
    total = buckets[-1][1] if buckets else 0
    out = {}
    for q in (0.5, 0.99):
        bound = next((le for le, n in buckets if n >= q * total), float("nan"))
        out[f"p{int(q * 100)}_ms_at_most"] = round(bound * 1e3, 2)
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=600.0, help="seconds of load (60: the short setting)")
    p.add_argument("--warmup", type=float, default=None, help="seconds before RSS is taken as the start (10%%)")
    p.add_argument("--writers", type=int, default=64)
    p.add_argument("--rate", type=float, default=0.0,
                   help="inserts per second of each writer (0: back to back, the server saturated)")
    p.add_argument("--writer-procs", type=int, default=4)
    p.add_argument("--samplers", type=int, default=2)
    p.add_argument("--sample-rate", type=float, default=0.0,
                   help="batches per second of each sampler (0: back to back)")
    p.add_argument("--batch-size", type=int, default=128, help="the learner's batch (paper presets: 128)")
    p.add_argument("--max-size", type=int, default=2000, help="table capacity, sequences (112 KB each)")
    p.add_argument("--server-cpus", help="CPUs of the server process (e.g. 0); default: any")
    p.add_argument("--client-cpus", help="CPUs of the writer and sampler processes (e.g. 1); default: any")
    p.add_argument("--acks", default="memory,durable", help="ways of acknowledging to run, in order")
    p.add_argument("--checkpoint-interval", type=float, default=10.0, help="the server's, seconds")
    p.add_argument("--resend-bytes", type=int, default=64 << 20,
                   help="what each durable writer may keep for a resend (max_unconfirmed_bytes)")
    p.add_argument("--json", help="also write the result here")
    args = p.parse_args(argv)
    results = {"fsync_per_request": _fsync_cost(REPO / "runs")}
    for acks in args.acks.split(","):
        if acks not in ("memory", "durable"):
            raise SystemExit(f"--acks: memory or durable, got {acks!r}")
        results[acks] = soak(args, acks)
    text = json.dumps(results, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    return results


def _fsync_cost(directory: Path, n: int = 200, size: int = 112_468) -> dict:
    """p50/p99 of appending one request's bytes to a log and fsyncing it: what a
    write-ahead log synced before each acknowledgement would add to every insert, at least."""
    directory.mkdir(exist_ok=True)
    path = directory / f".fsync-probe-{os.getpid()}"
    data = os.urandom(size)
    lat = []
    try:
        with open(path, "wb") as f:
            for _ in range(n):
                t0 = time.perf_counter()
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
                lat.append(time.perf_counter() - t0)
    finally:
        path.unlink(missing_ok=True)
    lat = np.asarray(lat)
    return {"bytes": size, "p50_ms": round(float(np.percentile(lat, 50)) * 1e3, 3),
            "p99_ms": round(float(np.percentile(lat, 99)) * 1e3, 3),
            "serial_appends_per_s": round(float(1 / lat.mean()), 1)}


def soak(args, acks: str) -> dict:
    from services.replay.spec import overcooked_paper_spec


    warmup = args.warmup if args.warmup is not None else 0.1 * args.duration
    resend = args.resend_bytes if acks == "durable" else 0
    ckpt = tempfile.mkdtemp(prefix="soak-ckpt-", dir=REPO / "runs")

    from services.replay.client import ReplayClient

    workers = args.writers + args.samplers + 16
    server_cpus, client_cpus = _cpus(args.server_cpus), _cpus(args.client_cpus)
    server = subprocess.Popen(
        [sys.executable, "-m", "services.replay.cli", "--port", "0", "--no-auth", "--spec", "overcooked-paper",
         "--max-size", str(args.max_size), "--min-size", str(args.batch_size), "--workers", str(workers),
         "--metrics-port", str(_free_port()), "--log-level", "WARNING", "--checkpoint-dir", ckpt,
         "--checkpoint-interval", str(args.checkpoint_interval)], cwd=REPO, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True, preexec_fn=lambda: _pin(server_cpus))
    target = metrics_url = None
    for line in server.stdout:
        if line.startswith("replay serving on"):
            target = line.split()[3]
        if line.startswith("replay: ") and "metrics on " in line:
            metrics_url = f"http://{line.split('metrics on ', 1)[1].split(',')[0].strip()}/metrics"
            break
    if target is None or metrics_url is None:
        raise SystemExit(f"the replay server did not start: {server.stdout.read()}")
    threading.Thread(target=lambda: [None for _ in server.stdout], daemon=True).start()
    try:
        rss_start_of_run = _rss_mb(server.pid)
        start = time.time()
        deadline = start + args.duration
        out = mp.get_context("spawn").Queue()
        procs = []
        per = [args.writers // args.writer_procs + (i < args.writers % args.writer_procs)
               for i in range(args.writer_procs)]
        for i, n in enumerate(per):
            procs.append(mp.get_context("spawn").Process(
                target=writer_process,
                args=(target, "overcooked-paper", n, 1000 * i, deadline, args.rate, out, client_cpus, resend)))
        procs.append(mp.get_context("spawn").Process(
            target=sampler_process,
            args=(target, args.samplers, args.batch_size, deadline, args.sample_rate, out, client_cpus)))
        for pr in procs:
            pr.start()
        rss = []
        while time.time() < deadline:
            rss.append((time.time() - start, _rss_mb(server.pid)))
            time.sleep(2)
        answers = [out.get(timeout=args.duration + 300) for _ in procs]
        for pr in procs:
            pr.join(60)
        elapsed = time.time() - start
        rss.append((elapsed, _rss_mb(server.pid)))
        with ReplayClient(target, timeout=60) as c:
            info = c.info()
        server_insert = _server_quantiles(metrics_url, "decadqn_replay_insert_latency_seconds")
        server_sample = _server_quantiles(metrics_url, "decadqn_replay_sample_latency_seconds")
    finally:
        server.terminate()
        server.wait(60)
        shutil.rmtree(ckpt, ignore_errors=True)

    w_lat, acked, dups, errors = [], 0, 0, []
    s_lat, batches = [], 0
    for kind, items in answers:
        if kind == "writer":
            for lat, a, d, e in items:
                w_lat.append(np.frombuffer(lat, np.float32))
                acked += a
                dups += d
                errors += e
        else:
            for lat, n, e in items:
                s_lat.append(np.frombuffer(lat, np.float32)[1:])  # the first waits for min_size
                batches += n
                errors += e
    w_lat = np.concatenate(w_lat) if w_lat else np.zeros(0)
    s_lat = np.concatenate(s_lat) if s_lat else np.zeros(0)
    after = [m for t, m in rss if t >= warmup]
    result = {
        "acks": acks, "resend_bytes_per_writer": resend, "checkpoint_interval_s": args.checkpoint_interval,
        "duration_s": round(elapsed, 1), "writers": args.writers, "writer_procs": args.writer_procs,
        "rate_per_writer": args.rate, "batches_per_s_per_sampler": args.sample_rate,
        "samplers": args.samplers, "batch_size": args.batch_size, "max_size": args.max_size,
        "server_cpus": sorted(server_cpus or []), "client_cpus": sorted(client_cpus or []),
        "sequence_bytes": overcooked_paper_spec().sequence_nbytes,
        "inserts_per_s": round(acked / elapsed, 1), "samples_per_s": round(batches * args.batch_size / elapsed, 1),
        "insert_p50_ms": round(float(np.percentile(w_lat, 50)) * 1e3, 2) if w_lat.size else None,
        "insert_p99_ms": round(float(np.percentile(w_lat, 99)) * 1e3, 2) if w_lat.size else None,
        "sample_p50_ms": round(float(np.percentile(s_lat, 50)) * 1e3, 2) if s_lat.size else None,
        "sample_p99_ms": round(float(np.percentile(s_lat, 99)) * 1e3, 2) if s_lat.size else None,
        "server_insert_latency": server_insert, "server_sample_latency": server_sample,
        "rss_mb_before_load": round(rss_start_of_run, 1),
        "rss_mb_after_warmup": round(after[0], 1), "rss_mb_end": round(after[-1], 1),
        "rss_mb_max_after_warmup": round(max(after), 1),
        "rss_growth_after_warmup_pct": round(100 * (after[-1] - after[0]) / after[0], 1),
        "errors": len(errors), "error_samples": errors[:3],
        "acknowledged_inserts": acked, "server_inserts": int(info.inserts), "duplicates_acknowledged": dups,
        "stored_exactly_acknowledged": int(info.inserts) == acked,
    }
    return result


if __name__ == "__main__":
    main()
