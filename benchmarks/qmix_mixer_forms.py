"""The QMIX mixer's TD loss and gradient in our form beside the batched-matmul form (issue 31).

    .venv/bin/python benchmarks/qmix_mixer_forms.py [--reps 30] [--map 3m]

Our `QMixMixer` writes the first mixing layer as an einsum over the agents and the second as a
weighted sum over the embedding. JaxMARL's `qmix_rnn.py` writes both as batched matmuls
(`[T, B, 1, N] @ [T, B, N, E]`, then `[T, B, 1, E] @ [T, B, E, 1]`). The second form is written
here from that description, on our mixer's own parameters, so both compute the same numbers
(checked before timing). Each call is the value and gradient (parameters and utilities) of the
squared TD error between the online mixer at the taken utilities and the target mixer at the
next ones, on one batch of a fused SMAX run's shape: 128 steps x 32 sequences, the map's world
state. The calls alternate (`roofline.interleaved`). It answers for the mixer only.
"""
from __future__ import annotations

import argparse
from pathlib import Path
import sys

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def matmul_form(params, q, s):
    import jax
    import jax.numpy as jnp

    p = params["params"]
    T, B, N = q.shape

    def dense(x, name):
        return x @ p[name]["kernel"] + p[name]["bias"]

    def hyper(name, x):
        return dense(jax.nn.relu(dense(x, f"{name}_0")), f"{name}_1")

    w1 = jnp.abs(hyper("hyper_w1", s)).reshape(T, B, N, -1)
    b1 = dense(s, "hyper_b1")[:, :, None, :]
    w2 = jnp.abs(hyper("hyper_w2", s))[..., None]
    b2 = hyper("hyper_b2", s)[:, :, None, :]
    hidden = jax.nn.elu(jnp.matmul(q[:, :, None, :], w1) + b1)
    return (jnp.matmul(hidden, w2) + b2)[:, :, 0, 0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--map", default="3m")
    ap.add_argument("--reps", type=int, default=30)
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np
    import roofline

    from decadqn_core import config as C
    from decadqn_core import presets
    from decadqn_core.algos.factorized import build_qmix
    from decadqn_core.envs import make_env

    cfg = C.load(presets.resolve(f"smax/{args.map}"), ["algo.name=qmix"])
    spec = make_env(cfg.env).spec
    mixer = build_qmix(spec, cfg)
    T, B, N = 128, 32, spec.num_agents
    k = jax.random.split(jax.random.PRNGKey(0), 4)
    q, q_next = jax.random.normal(k[0], (T, B, N)), jax.random.normal(k[1], (T, B, N))
    state = jax.random.normal(k[2], (T, B, *spec.state_shape))
    params = mixer.init(k[3], q, state)
    target = jax.tree_util.tree_map(lambda x: x * 1.01, params)

    def program(form):
        def loss(p, q_sel, q_nxt):
            y = jax.lax.stop_gradient(form(target, q_nxt, state))
            return jnp.mean((form(p, q_sel, state) - y) ** 2)
        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))

    forms = {"ours (einsum, weighted sum)": program(mixer.apply), "batched matmuls": program(matmul_form)}
    values = {name: jax.device_get(f(params, q, q_next)) for name, f in forms.items()}
    (v0, g0), (v1, g1) = values.values()
    np.testing.assert_allclose(v0, v1, rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(g0), jax.tree_util.tree_leaves(g1)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-9)
    times = roofline.interleaved({name: (f, (params, q, q_next)) for name, f in forms.items()}, args.reps)
    print(f"SMAX {args.map}: {T} x {B} x {N} utilities, state {spec.state_shape}, embed {cfg.algo.mixer_embed_dim}, "
          f"hypernet {cfg.algo.hypernet_hidden}; median of {args.reps} alternating calls")
    print("| form | ms a call (value and gradient, online and target mixer) |")
    print("|---|---|")
    for name, t in times.items():
        print(f"| {name} | {1e3 * t:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
