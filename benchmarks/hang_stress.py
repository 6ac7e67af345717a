"""Stress for the init deadlock (docs/algorithms.md, "A hang that is gone"): every algorithm x
shared and independent agents x 1 and 3 vmapped seeds, init and first chunk of a fused SMAX
3m run, each in a fresh process on this machine's XLA CPU pool, repeated.

    .venv/bin/python benchmarks/hang_stress.py [--repeats 3] [--timeout 300] [--out FILE]

A process that does not finish within --timeout is a hang: its native and Python stacks
(py-spy dump --native) are printed, then it is killed. The claim: 0 hangs in runs x repeats;
one hang refutes it. (Before the fix: 7 hangs in 7 tries of fused VDN with independent agents.)
"""
from __future__ import annotations

import argparse
import itertools
import os
from pathlib import Path
import shutil
import subprocess
import sys
import tempfile
import time

REPO = Path(__file__).resolve().parents[1]
ALGOS = ("dec_adqn", "iql", "vdn", "qmix", "qplex")

CHILD = """
import sys
from decadqn_core import config as C
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR
algo, shared, seeds, preset = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
cfg = C.load(CONFIG_DIR / "smoke" / preset,
             [f"algo.name={algo}", f"network.share_agent_params={shared}", f"network.agent_id={shared}",
              f"train.num_seeds={seeds}", "network.hidden=64", "train.test_interval=0", "train.watchdog_s=0",
              "run.progress_bar=false"])
cfg = C.replace(cfg, train={"total_timesteps": cfg.train.log_interval, "learning_starts": 0})
t = FusedTrainer(cfg)
t.train([None] * seeds if seeds > 1 else None, on_row=[None] * seeds if seeds > 1 else None)
print("OK", flush=True)
"""


def stacks(pid: int) -> str:
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    try:
        return subprocess.run([spy, "dump", "--native", "--pid", str(pid)], capture_output=True, text=True,
                              timeout=60).stdout
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"(no stacks: {exc})"


def one(algo: str, shared: bool, seeds: int, timeout: float, logdir: Path, preset: str) -> tuple[str, float]:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO))
    log = logdir / f"{algo}-{'shared' if shared else 'indep'}-{seeds}.log"
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.Popen([sys.executable, "-c", CHILD, algo, str(shared).lower(), str(seeds), preset],
                                stdout=f, stderr=subprocess.STDOUT, env=env, cwd=REPO)
        try:
            rc = proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            print(f"HANG {algo} shared={shared} seeds={seeds} after {timeout:.0f} s; stacks:\n{stacks(proc.pid)}",
                  flush=True)
            proc.kill()
            proc.wait()
            return "hang", time.perf_counter() - t0
    wall = time.perf_counter() - t0
    if rc != 0 or "OK" not in log.read_text():
        print(f"FAIL {algo} shared={shared} seeds={seeds} exit {rc}:\n" + "\n".join(log.read_text().splitlines()[-15:]))
        return "fail", wall
    return "ok", wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=300)
    ap.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    ap.add_argument("--out", type=Path, help="also write the table here (markdown)")
    ap.add_argument("--preset", default="smax_3m.yaml", help="a configs/smoke preset (dpomdp_dectiger.yaml: the "
                    "same initialisers and vmapped programs, compiled in seconds rather than a minute)")
    args = ap.parse_args(argv)
    logdir = Path(tempfile.mkdtemp(prefix="hang_stress_"))
    cases = list(itertools.product(args.algos, (True, False), (1, 3)))
    counts: dict = {}
    for rep in range(args.repeats):
        for algo, shared, seeds in cases:
            outcome, wall = one(algo, shared, seeds, args.timeout, logdir, args.preset)
            counts.setdefault((algo, shared, seeds), []).append((outcome, wall))
            print(f"repeat {rep + 1}: {algo:8s} {'shared' if shared else 'indep ':6s} seeds={seeds}: {outcome} "
                  f"in {wall:.0f} s", flush=True)
    runs = sum(len(v) for v in counts.values())
    hangs = sum(o == "hang" for v in counts.values() for o, _ in v)
    fails = sum(o == "fail" for v in counts.values() for o, _ in v)
    lines = [f"`python benchmarks/hang_stress.py {' '.join(argv if argv is not None else sys.argv[1:])}` "
             f"(preset configs/smoke/{args.preset}, hidden 64, XLA's CPU pool as this machine has it: "
             f"{os.cpu_count()} cores):", "",
             f"{runs} processes ({len(cases)} cases x {args.repeats} repeats, timeout {args.timeout:.0f} s): "
             f"{hangs} hangs, {fails} failures", "", "| algorithm | agents | seeds | outcomes | wall (s) |",
             "|---|---|---|---|---|"]
    for (algo, shared, seeds), v in counts.items():
        lines.append(f"| {algo} | {'shared' if shared else 'independent'} | {seeds} | "
                     f"{', '.join(o for o, _ in v)} | {', '.join(f'{w:.0f}' for _, w in v)} |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 1 if hangs or fails else 0


if __name__ == "__main__":
    sys.exit(main())
