"""glibc malloc's settings against its defaults, whole processes, alternating (issue 31).

    .venv/bin/python benchmarks/malloc_ab.py [--reps 3] [--workloads compile train update]

The question: does XLA's CPU runtime lose time to glibc handing large freed blocks back to
the kernel (mmap/munmap, heap trimming) and faulting fresh pages in on the next call? A
single-process probe with the batch closed over as constants said so (2x on a gradient
step). This checks it on the project's real workloads. Each runs as a fresh process (glibc
reads these variables when a process starts), once with the environment cleared of glibc's
malloc variables (its defaults) and once with MALLOC_ENV below, alternating which goes
first. Per run: wall time, the CPU time of the process and its
children, and their minor page faults (getrusage). Workloads:

* `compile`: the suite's kind of work. XLA compiling, at the suite's reduced optimisation
  and without the persistent cache, the init and a training chunk of a fused trainer for
  VDN, QMIX and Dec-ADQN on the SMAX 3m smoke preset.
* `train`: a user's kind of work. `decadqn train --mode fused` of VDN on the SMAX 3m paper
  preset at hidden 64, 1.5e5 env steps, no tests: start-up, compiles and training.
* `update`: Dec-ADQN's and VDN's gradient steps on one SMAX 3m batch, each jitted and called
  as a program of its own (what a distributed learner does), median of 15 calls.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import resource
import statistics
import subprocess
import sys
import tempfile
import time

REPO = Path(__file__).resolve().parents[1]

# Blocks up to 32 MiB (glibc's largest mmap threshold) from the heap, the heap never trimmed,
# grown in steps of 1 GiB of address space.
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(32 * 1024 * 1024), "MALLOC_TRIM_THRESHOLD_": str(200 * 10**9),
              "MALLOC_TOP_PAD_": str(10**9)}

COMPILE = """
import time, jax
jax.config.update("jax_enable_compilation_cache", False)
from decadqn_core import config as C
from decadqn_core.fused import FusedTrainer
t0 = time.perf_counter()
for algo in ("vdn", "qmix", "dec_adqn"):
    tr = FusedTrainer(C.load("configs/smoke/smax_3m.yaml", [f"algo.name={algo}"]))
    state = tr.init()
    tr.make_chunk(1).lower(state).compile()
print(f"RESULT {time.perf_counter() - t0:.3f}")
"""

UPDATE = """
import statistics, time, jax
from decadqn_core import config as C
from decadqn_core.fused import FusedTrainer
from decadqn_core import sequences as S
out = []
for algo in ("dec_adqn", "vdn"):
    cfg = C.load("configs/paper/smax_3m.yaml", [f"algo.name={algo}", "network.hidden=64", "train.num_envs=12",
                  "train.test_interval=0", "train.learning_starts=1536", "train.total_timesteps=1000000"])
    tr = FusedTrainer(cfg)
    state = tr.init()
    collect = jax.jit(tr._collect, donate_argnums=0)
    for _ in range(3):
        state, _, key = collect(state)
    batch = jax.jit(lambda b, k: S.buffer_sample(b, k, 32))(state.buffer, key)
    step = jax.jit(tr.learner.update).lower(state.train, batch, key).compile()
    jax.block_until_ready(step(state.train, batch, key))
    times = []
    for _ in range(15):
        t0 = time.perf_counter()
        jax.block_until_ready(step(state.train, batch, key))
        times.append(time.perf_counter() - t0)
    out.append(f"{algo}={statistics.median(times) * 1e3:.1f}ms")
print("RESULT " + " ".join(out))
"""


def workload(name: str, tmp: Path) -> list[str]:
    if name == "compile":
        return [sys.executable, "-c", COMPILE]
    if name == "update":
        return [sys.executable, "-c", UPDATE]
    return [sys.executable, "-m", "services.cli", "train", "--mode", "fused", "--config", "smax/3m",
            "--set", "algo.name=vdn", "--set", "network.hidden=64", "--set", "train.total_timesteps=150000",
            "--set", "train.test_interval=0", "--set", "run.progress_bar=false", "--set", f"run.run_dir={tmp}"]


def run_once(cmd: list[str], tuned: bool, env_extra: dict) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    env.update(env_extra, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    if tuned:
        env.update(MALLOC_ENV)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"{cmd[:4]} exited {p.returncode}:\n{(p.stdout + p.stderr)[-3000:]}")
    result = [line[7:] for line in p.stdout.splitlines() if line.startswith("RESULT ")]
    return {"wall_s": wall, "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
            "minor_faults": after.ru_minflt - before.ru_minflt, "result": result[-1] if result else None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--workloads", nargs="+", default=["compile", "train", "update"],
                    choices=["compile", "train", "update"])
    ap.add_argument("--out", type=Path, help="also write every run as JSON here")
    args = ap.parse_args(argv)
    extra = {"JAX_DISABLE_MOST_OPTIMIZATIONS": "1"}
    rows, raw = [], {}
    for name in args.workloads:
        runs = {False: [], True: []}
        for rep in range(args.reps):
            for tuned in ((False, True) if rep % 2 == 0 else (True, False)):
                with tempfile.TemporaryDirectory() as tmp:
                    r = run_once(workload(name, Path(tmp)), tuned, extra if name == "compile" else {})
                runs[tuned].append(r)
                print(f"{name} {'tuned' if tuned else 'default'} rep {rep}: {json.dumps(r)}", flush=True)
        raw[name] = {"default": runs[False], "tuned": runs[True]}
        med = {t: {k: statistics.median(r[k] for r in runs[t]) for k in ("wall_s", "cpu_s", "minor_faults")}
               for t in runs}
        for t in (False, True):
            rows.append(f"| {name} | {'MALLOC_ENV' if t else 'glibc defaults'} | {med[t]['wall_s']:.1f} | "
                        f"{med[t]['cpu_s']:.1f} | {med[t]['minor_faults'] / 1e3:.0f}k | "
                        f"{'; '.join(str(r['result']) for r in runs[t])} | "
                        f"{med[False]['wall_s'] / med[t]['wall_s']:.2f}x |")
    print(f"\n{args.reps} runs each, alternating; medians. MALLOC_ENV: "
          + " ".join(f"{k}={v}" for k, v in MALLOC_ENV.items()))
    print("| workload | malloc | wall (s) | CPU (s) | minor faults | its own result per run | speed-up (wall) |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    if args.out:
        args.out.write_text(json.dumps(raw, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
