"""What a replay role's process pays to load its code before it serves: the modules its Ray
worker imports (services.roles.ray_roles, the replay host and server, the registry's module,
metrics), now without JAX, against the same plus decadqn_core.optim (what services.run_config
imported before decadqn_core.budget, and with it jax and optax), side by side.

    .venv/bin/python benchmarks/replay_start.py [--repeats 5]

Each repeat starts a fresh interpreter per way, the order alternating; prints the median wall
seconds and peak RSS (MiB) of each way and their ratio."""
from __future__ import annotations

import argparse
import json
from pathlib import Path
import statistics
import subprocess
import sys

ROOT = Path(__file__).resolve().parents[1]
REPLAY_MODULES = ("services.roles.ray_roles, services.roles.replay_host, services.replay.server, "
                  "services.replay.spec, services.rpc.addresses, services.observe.metrics")
PROBE = """
import json, resource, sys, time
t = time.perf_counter()
import {modules}
print(json.dumps({{"s": time.perf_counter() - t, "rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "jax": "jax" in sys.modules}}))
"""
WAYS = {"now": REPLAY_MODULES, "before (with decadqn_core.optim)": REPLAY_MODULES + ", decadqn_core.optim"}


def probe(modules: str) -> dict:
    r = subprocess.run([sys.executable, "-c", PROBE.format(modules=modules)], cwd=ROOT, capture_output=True,
                       text=True, check=True)
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    got: dict[str, list[dict]] = {w: [] for w in WAYS}
    for i in range(args.repeats):
        for way in (list(WAYS) if i % 2 == 0 else list(WAYS)[::-1]):
            got[way].append(probe(WAYS[way]))
    med = {w: (statistics.median(x["s"] for x in v), statistics.median(x["rss_mib"] for x in v), v[0]["jax"])
           for w, v in got.items()}
    for way, (s, rss, jax) in med.items():
        print(f"{way:34s} {s:6.2f} s  {rss:6.0f} MiB peak RSS  jax imported: {jax}")
    (now_s, now_rss, _), (old_s, old_rss, _) = med.values()
    print(f"before / now: {old_s / now_s:.1f}x the time, {old_rss / now_rss:.1f}x the memory "
          f"({args.repeats} repeats, medians)")


if __name__ == "__main__":
    main()
