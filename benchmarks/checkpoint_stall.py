"""How long a replay checkpoint stalls inserts, at a large table: the copy-on-write
snapshot (the default) against holding inserts for the whole write (`hold_inserts=True`,
the behaviour before), side by side in one process, alternating.

    .venv/bin/python benchmarks/checkpoint_stall.py                      # 4000 x 112 KB = 450 MB
    .venv/bin/python benchmarks/checkpoint_stall.py --max-size 10000     # 784 MB (the paper's)

One thread inserts one OvercookedV2 paper sequence at a time into a full table, as fast as
it can; the main thread writes checkpoints. Reported per mode: checkpoint seconds, inserts
completed while it was written, and the longest and p99 insert latency during it.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import tempfile
import threading
import time

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv: list[str] | None = None) -> dict:
    from services.replay.checkpoint import Checkpointer
    from services.replay.rate_limiter import RateLimiter
    from services.replay.spec import overcooked_paper_spec
    from services.replay.table import Table

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--max-size", type=int, default=4000)
    p.add_argument("--rounds", type=int, default=2, help="checkpoints per mode (alternating)")
    p.add_argument("--dir", default=None, help="where checkpoints go (default: a temporary directory)")
    args = p.parse_args(argv)

    spec = overcooked_paper_spec()
    table = Table("replay", args.max_size, RateLimiter(1, None, None), spec, seed=0)
    rng = np.random.default_rng(0)
    row = {f.name: (rng.integers(0, 2, (1, *f.shape)).astype(f.dtype) if f.dtype != "bool"
                    else np.zeros((1, *f.shape), bool)) for f in spec.fields}
    batch = {k: np.repeat(v, 256, axis=0) for k, v in row.items()}
    for _ in range(0, args.max_size, 256):
        table.insert(batch, 256)

    log: list[tuple[float, float]] = []  # (end time, latency) of each insert
    stop = threading.Event()

    def insert_forever() -> None:
        while not stop.is_set():
            t0 = time.perf_counter()
            table.insert(row, 1)
            t1 = time.perf_counter()
            log.append((t1, t1 - t0))

    writer = threading.Thread(target=insert_forever, daemon=True)
    writer.start()
    results = {"hold_inserts": [], "copy_on_write": []}
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        ck = Checkpointer(tmp, keep=1)
        time.sleep(1.0)
        for _ in range(args.rounds):
            for mode in ("hold_inserts", "copy_on_write"):
                start = time.perf_counter()
                ck.save(table, hold_inserts=mode == "hold_inserts")
                end = time.perf_counter()
                time.sleep(0.5)  # let the insert that waited through the end land
                during = [t for t, _ in log if start <= t <= end]  # completed while it was written
                # Every insert that overlapped the write, the one that waited through it included.
                lat = np.array([lat for t, lat in log if t >= start and t - lat <= end] or [0.0])
                results[mode].append({"checkpoint_s": round(end - start, 2), "inserts_during": len(during),
                                      "max_insert_ms": round(float(lat.max()) * 1e3, 1),
                                      "p99_insert_ms": round(float(np.percentile(lat, 99)) * 1e3, 2)})
                time.sleep(1.0)
    stop.set()
    writer.join(5)
    out = {"max_size": args.max_size, "table_mb": round(args.max_size * spec.sequence_nbytes / 2**20, 1),
           **results}
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
