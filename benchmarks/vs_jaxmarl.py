"""Our fused trainer against JaxMARL's own QLearning scripts, side by side, whole processes.

    .venv/bin/python benchmarks/vs_jaxmarl.py --jaxmarl /path/to/JaxMARL

`--jaxmarl` is a checkout of FLAIROx/JaxMARL: its `baselines/QLearning/{vdn,qmix}_rnn.py`
are run as they are, with hydra overrides (`+alg=ql_rnn_smax`, the map, the hidden size, the
length, no test during training, no saving), by this interpreter; they need `hydra-core`,
`omegaconf`, `flashbax` and `wandb` (`make bench-deps`). Nothing of JaxMARL is imported here.

Ours runs as `decadqn train --mode fused` on the matching preset (`smax/<map>` with the
algorithm, hidden size and length set, `train.test_interval=0`). Each pair runs one after the
other, alternating which goes first, at two lengths; the marginal env steps/s between the
lengths cancels start-up and compilation. The table prints wall times, the marginal rates,
their ratio and the load average around each run.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time

REPO = Path(__file__).resolve().parents[1]


def jaxmarl_cmd(root: Path, algo: str, steps: float, hidden: int, smax_map: str, seeds: int) -> tuple[list, Path]:
    script = root / "baselines" / "QLearning" / f"{algo}_rnn.py"
    if not script.exists():
        raise SystemExit(f"--jaxmarl: {script} not found (give the root of a FLAIROx/JaxMARL checkout)")
    return [sys.executable, script.name, "+alg=ql_rnn_smax", f"alg.MAP_NAME={smax_map}",
            f"alg.HIDDEN_SIZE={hidden}", f"alg.TOTAL_TIMESTEPS={steps:g}", "alg.TEST_DURING_TRAINING=False",
            f"NUM_SEEDS={seeds}", "SAVE_PATH=null", "WANDB_MODE=disabled"], script.parent


def ours_cmd(algo: str, steps: float, hidden: int, smax_map: str, seeds: int, run_dir: str,
             extra: list[str]) -> tuple[list, Path]:
    sets = [f"algo.name={algo}", f"network.hidden={hidden}", f"train.total_timesteps={int(steps)}",
            "train.test_interval=0", "run.progress_bar=false", f"run.run_dir={run_dir}", f"train.num_seeds={seeds}",
            *extra]
    cmd = [sys.executable, "-m", "services.cli", "train", "--mode", "fused", "--config", f"smax/{smax_map}"]
    for s in sets:
        cmd += ["--set", s]
    return cmd, REPO


def timed(cmd: list, cwd: Path, log: Path) -> dict:
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"), WANDB_MODE="disabled",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    with open(log, "w") as out:
        rc = subprocess.run(cmd, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT).returncode
    wall = time.perf_counter() - t0
    if rc != 0:
        tail = log.read_text().splitlines()[-20:]
        raise SystemExit(f"{' '.join(map(str, cmd))} exited {rc}; log {log}:\n" + "\n".join(tail))
    return {"wall_s": wall, "load": (load0 + os.getloadavg()[0]) / 2}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jaxmarl", type=Path, required=True, help="root of a FLAIROx/JaxMARL checkout")
    ap.add_argument("--algos", nargs="+", default=["vdn", "qmix"], choices=["vdn", "qmix", "iql"])
    ap.add_argument("--lengths", nargs=2, type=float, default=[2e5, 6e5], metavar=("SHORT", "LONG"))
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--map", default="3m")
    ap.add_argument("--seeds", type=int, default=1, help="vmapped seeds in both (JaxMARL's NUM_SEEDS)")
    ap.add_argument("--set", dest="extra", action="append", default=[],
                    help="extra override for our runs only (e.g. network.share_agent_params=true)")
    args = ap.parse_args(argv)

    logs = Path(tempfile.mkdtemp(prefix="vs_jaxmarl_"))
    results: dict = {}
    first_ours = False
    for algo in args.algos:
        for steps in args.lengths:
            pair = [("jaxmarl", jaxmarl_cmd(args.jaxmarl, algo, steps, args.hidden, args.map, args.seeds)),
                    ("ours", ours_cmd(algo, steps, args.hidden, args.map, args.seeds, str(logs / "runs"), args.extra))]
            if first_ours:
                pair.reverse()
            first_ours = not first_ours
            for who, (cmd, cwd) in pair:
                r = timed(cmd, cwd, logs / f"{who}_{algo}_{steps:g}.log")
                results[(algo, who, steps)] = r
                print(f"{algo:5s} {who:8s} {steps:>9.0f} env steps: {r['wall_s']:7.1f} s (load {r['load']:.1f})",
                      flush=True)

    short, long_ = args.lengths
    print(f"\nSMAX {args.map}, hidden {args.hidden}, {args.seeds} seed(s); JaxMARL +alg=ql_rnn_smax; "
          f"ours smax/{args.map} {' '.join(args.extra)}; {os.cpu_count()} CPUs, "
          f"JAX_PLATFORMS={os.environ.get('JAX_PLATFORMS', 'cpu')}")
    print(f"| algorithm | run | {short:.0e} env steps | {long_:.0e} env steps | marginal env steps/s | ours / JaxMARL "
          "| load |")
    print("|---|---|---|---|---|---|---|")
    for algo in args.algos:
        rate = {}
        for who in ("jaxmarl", "ours"):
            a, b = results[(algo, who, short)], results[(algo, who, long_)]
            rate[who] = args.seeds * (long_ - short) / max(b["wall_s"] - a["wall_s"], 1e-9)
        for who in ("jaxmarl", "ours"):
            a, b = results[(algo, who, short)], results[(algo, who, long_)]
            ratio = f"**{rate['ours'] / rate['jaxmarl']:.2f}x**" if who == "ours" else ""
            name = f"JaxMARL `{algo}_rnn.py`" if who == "jaxmarl" else f"`decadqn train --mode fused` {algo}"
            print(f"| {algo} | {name} | {a['wall_s']:.1f} s | {b['wall_s']:.1f} s | {rate[who]:,.0f} | {ratio} "
                  f"| {a['load']:.1f}, {b['load']:.1f} |")
    print(f"\nlogs: {logs}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
