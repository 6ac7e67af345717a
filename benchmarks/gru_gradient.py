"""The GRU's gradient in the loop against out of it (network.gru_products), shape by shape (issue 31).

    .venv/bin/python benchmarks/gru_gradient.py [--shapes 128,32,448,448 128,96,64,64 ...] [--reps 11]

For each T,B,F,H: ResetGRU over [T, B, F] with B rows and width H, the value and gradient of
a loss of its outputs with respect to the input, h0 and every parameter, jitted, with
`products` per_step (autodiff of the loop) and hoisted (layers.hoisted_gru); the median of
--reps interleaved calls each, the ratio, and what `auto` picks. Also the forward alone (the
hoisted forward is the per-step loop: the ratio should read 1).
"""
from __future__ import annotations

import argparse
from pathlib import Path
import statistics
import sys
import time

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DEFAULT_SHAPES = ["128,32,448,448", "128,32,64,64", "128,96,64,64", "128,384,64,64", "128,96,512,512",
                  "128,12,128,128"]


def programs(T: int, B: int, F: int, H: int):
    import jax
    import jax.numpy as jnp

    from decadqn_core.networks.layers import ResetGRU

    k = jax.random.split(jax.random.PRNGKey(0), 4)
    h0 = jax.random.normal(k[0], (B, H)) * 0.5
    xs = jax.random.normal(k[1], (T, B, F))
    firsts = jax.random.bernoulli(k[2], 0.05, (T, B))
    w = jax.random.normal(k[3], (T, B, H))
    params = ResetGRU(H).init(jax.random.PRNGKey(1), h0, xs, firsts)
    out = {}
    for mode in ("per_step", "hoisted"):
        gru = ResetGRU(H, mode)
        loss = lambda p, h0, xs, gru=gru: jnp.sum(jnp.tanh(gru.apply(p, h0, xs, firsts)[1]) * w)
        out[mode] = {"forward": (jax.jit(loss), (params, h0, xs)),
                     "gradient": (jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2))), (params, h0, xs))}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shapes", nargs="+", default=DEFAULT_SHAPES, metavar="T,B,F,H")
    ap.add_argument("--reps", type=int, default=11)
    args = ap.parse_args(argv)
    import jax

    from decadqn_core.networks.layers import hoists

    print("| T, B, F, H | forward per step / hoisted (ms) | gradient per step / hoisted (ms) | gradient speed-up "
          "| auto |")
    print("|---|---|---|---|---|")
    for spec in args.shapes:
        T, B, F, H = map(int, spec.split(","))
        progs = programs(T, B, F, H)
        for mode in progs.values():
            for fn, a in mode.values():
                jax.block_until_ready(fn(*a))
        times = {(m, p): [] for m in progs for p in progs[m]}
        for _ in range(args.reps):
            for m, mode in progs.items():
                for p, (fn, a) in mode.items():
                    t0 = time.perf_counter()
                    jax.block_until_ready(fn(*a))
                    times[(m, p)].append(time.perf_counter() - t0)
        med = {key: statistics.median(v) * 1e3 for key, v in times.items()}
        print(f"| {T}, {B}, {F}, {H} | {med[('per_step', 'forward')]:.1f} / {med[('hoisted', 'forward')]:.1f} | "
              f"{med[('per_step', 'gradient')]:.1f} / {med[('hoisted', 'gradient')]:.1f} | "
              f"{med[('per_step', 'gradient')] / med[('hoisted', 'gradient')]:.2f}x | "
              f"{'hoisted' if hoists(B, F, 'auto') else 'per step'} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
