"""Where the time of a fused run goes, against this machine's limit (issue 31).

    .venv/bin/python benchmarks/roofline.py [--algos vdn qmix dec_adqn] [--map 3m] [--hidden 64] \
        [--out docs/results/roofline.md]

For each algorithm on SMAX at the authors' settings (12 envs x 128 steps, batch 32 sequences
of 128 steps, shared agents with ids): XLA's cost analysis of the two compiled programs a
fused iteration is made of, one gradient step (FusedTrainer._learn_step: a sampled batch and
the update) and one rollout (FusedTrainer._collect), i.e. their FLOPs and bytes accessed; the
measured wall time of each (median of --reps calls after a warm-up); the achieved FLOP/s; and
this machine's dense float32 matmul peak (a 2048^3 jitted matmul), one call right after each
of the program's: the utilisation per program is the median over those pairs. Timings are of
a warm, already compiled program with nothing else of this project running; the FLOP and byte
counts are exact properties of the programs.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import statistics
import sys
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

THEIR_SETTINGS = ["train.num_envs=12", "train.num_steps=128", "train.buffer_size=4992", "train.batch_size=32",
                  "train.num_epochs=8", "network.share_agent_params=true", "network.agent_id=true",
                  "train.test_interval=0", "run.progress_bar=false", "train.watchdog_s=0"]


def timed(fn, reps: int) -> float:
    import jax

    jax.block_until_ready(fn())  # warm-up (and compile)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def interleaved(calls: dict, reps: int) -> dict:
    """{key: (fn, args)} -> {key: median seconds of fn(*args)}: one warm-up call each, then
    `reps` rounds calling each in turn, so that a noisy machine slows every one alike."""
    import jax

    for fn, args in calls.values():
        jax.block_until_ready(fn(*args))
    times = {k: [] for k in calls}
    for _ in range(reps):
        for k, (fn, args) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def peak_matmul(n: int = 2048):
    """(call, FLOPs) of a jitted n^3 float32 matmul: this machine's dense matmul peak."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
    f = jax.jit(lambda x, y: x @ y)
    return (lambda: f(a, b)), 2.0 * n ** 3


def matmul_peak(n: int = 2048, reps: int = 5) -> float:
    call, flops = peak_matmul(n)
    return flops / timed(call, reps)


def timed_beside_peak(fn, reps: int) -> tuple[float, float, list[float]]:
    """(median time of fn, median peak FLOP/s, t_peak / t_fn per pair): each call of fn is followed by one of the
    peak matmul, and each pair's FLOP rate ratio is one utilisation sample, so that a machine
    whose speed drifts (these shared VMs: 170-340 GFLOP/s within minutes) divides like by like."""
    import jax

    peak, peak_flops = peak_matmul()
    jax.block_until_ready(fn())
    jax.block_until_ready(peak())
    times, peaks = [], []
    for _ in range(reps):
        for call, out in ((fn, times), (peak, peaks)):
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            out.append(time.perf_counter() - t0)
    return statistics.median(times), statistics.median([peak_flops / tp for tp in peaks]), \
        [tp / t for t, tp in zip(times, peaks)]


def matmul_flops(fn, *args) -> float:
    """2 x the multiply-adds of every dot_general and convolution in fn's jaxpr, with scan
    bodies counted `length` times. (XLA's cost analysis counts a while loop's body once: it
    reports a 128-step GRU as one step.) Loops of unknown trip count (while) count once."""
    import jax
    import numpy as np

    def count(jaxpr) -> float:
        total = 0.0
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            if name == "dot_general":
                (lc, rc), (lb, _) = eqn.params["dimension_numbers"]
                lhs, rhs = (v.aval.shape for v in eqn.invars)
                contract = np.prod([lhs[d] for d in lc]) if lc else 1
                out = np.prod(eqn.outvars[0].aval.shape)
                total += 2.0 * float(out) * float(contract)
            elif name == "conv_general_dilated":
                rhs = eqn.invars[1].aval.shape
                out = np.prod(eqn.outvars[0].aval.shape)
                total += 2.0 * float(out) * float(np.prod(rhs)) / float(rhs[0])
            for sub in jax.core.subjaxprs(eqn) if hasattr(jax.core, "subjaxprs") else _subjaxprs(eqn):
                total += count(sub) * (eqn.params.get("length", 1) if name == "scan" else 1)
        return total

    return count(jax.make_jaxpr(fn)(*args).jaxpr)


def _subjaxprs(eqn):
    for v in eqn.params.values():
        for x in (v if isinstance(v, (list, tuple)) else [v]):
            if hasattr(x, "jaxpr") and hasattr(x.jaxpr, "eqns"):
                yield x.jaxpr
            elif hasattr(x, "eqns"):
                yield x


def peak_matmul_flops(n: int = 2048) -> float:
    return 2.0 * n ** 3


def cost(compiled) -> tuple[float, float]:
    analysis = compiled.cost_analysis()
    if isinstance(analysis, (list, tuple)):
        analysis = analysis[0]
    return float(analysis.get("flops", 0.0)), float(analysis.get("bytes accessed", 0.0))


def their_config(algo: str, smax_map: str, hidden: int, overrides=()):
    """The SMAX paper preset at the authors' settings (THEIR_SETTINGS), then `overrides`."""
    from decadqn_core import config as C

    return C.load(REPO / "configs" / "paper" / f"smax_{smax_map}.yaml",
                  [f"algo.name={algo}", f"network.hidden={hidden}", *THEIR_SETTINGS, *overrides])


def fused_programs(algo: str, smax_map: str, hidden: int, overrides=()) -> dict:
    """{"gradient step": (jitted FusedTrainer._learn_step, its args), "rollout": (jitted
    _collect, its args)}, on a buffer that holds a batch to sample."""
    import jax

    from decadqn_core.fused import FusedTrainer

    cfg = their_config(algo, smax_map, hidden, overrides)
    trainer = FusedTrainer(cfg)
    state = trainer.init()
    collect = jax.jit(trainer._collect)
    key = None
    while key is None or int(state.buffer.size) < cfg.train.batch_size:
        state, _, key = collect(state)
    return {"gradient step": (jax.jit(trainer._learn_step), (state.train, state.buffer, key)),
            "rollout": (collect, (state,))}


def programs(algo: str, smax_map: str, hidden: int, reps: int, overrides=()) -> list[dict]:
    out = []
    for name, (fn, args) in fused_programs(algo, smax_map, hidden, overrides).items():
        compiled = fn.lower(*args).compile()
        xla_flops, nbytes = cost(compiled)
        flops = matmul_flops(fn, *args)
        seconds, peak, ratios = timed_beside_peak(lambda fn=compiled, args=args: fn(*args), reps)
        # ratios: t_peak / t_program per pair; times the FLOP ratio it is the utilisation.
        util = statistics.median([r * flops / peak_matmul_flops() for r in ratios])
        out.append({"algo": algo, "program": name, "flops": flops, "xla_flops": xla_flops, "bytes": nbytes,
                    "seconds": seconds, "peak": peak, "utilisation": util})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algos", nargs="+", default=["vdn", "qmix", "dec_adqn"])
    ap.add_argument("--map", default="3m")
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="config overrides on top of the authors' settings, e.g. network.gru_products=per_step")
    args = ap.parse_args(argv)
    import jax

    peak = matmul_peak()
    rows = [r for a in args.algos for r in programs(a, args.map, args.hidden, args.reps, args.set)]
    peak_after = matmul_peak()
    lines = [f"Machine: {jax.devices()[0].device_kind} ({jax.default_backend()}), dense float32 matmul peak "
             f"{peak / 1e9:.1f} GFLOP/s before and {peak_after / 1e9:.1f} after the programs (2048^3, median).", "",
             f"SMAX {args.map}, hidden {args.hidden}, the authors' settings (batch 32 x 128 steps, 12 envs x 128 "
             "steps); XLA cost analysis of the compiled programs, median wall time of warm calls.", "",
             "GFLOP: the matmul and convolution FLOPs of the program's jaxpr, scan bodies times their "
             "length (what the matmul peak bounds); XLA GFLOP and MB: XLA's cost analysis, which counts a loop "
             "body once (so a 128-step GRU as one step).", "",
             "of peak: the median over calls of the program's FLOP rate over the peak matmul's, each "
             "program call paired with a peak call right after it (peak GFLOP/s: the median of those).", "",
             "| algorithm | program | GFLOP | XLA GFLOP | XLA MB accessed | time (ms) | GFLOP/s | peak GFLOP/s "
             "| of peak |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        rate = r["flops"] / r["seconds"]
        lines.append(f"| {r['algo']} | {r['program']} | {r['flops'] / 1e9:.3f} | {r['xla_flops'] / 1e9:.3f} | "
                     f"{r['bytes'] / 1e6:.1f} | {r['seconds'] * 1e3:.1f} | {rate / 1e9:.2f} | {r['peak'] / 1e9:.0f} | "
                     f"{100 * r['utilisation']:.1f}% |")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(f"Made by `python benchmarks/roofline.py {' '.join(argv or sys.argv[1:])}`.\n\n{text}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
