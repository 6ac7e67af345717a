"""Our VDN gradient step beside one written in JaxMARL's form, on the same batch (issue 31).

    .venv/bin/python benchmarks/vdn_step_forms.py [--reps 15] [--set KEY=VALUE ...]

Is the fused VDN's shortfall against JaxMARL's `vdn_rnn.py` in the gradient step? The second
form is written here after the structure of that script's update, not taken from it: flax's
`nn.GRUCell` under `nn.scan`, the network vmapped over the agent axis with shared parameters,
zero initial carries, the double-Q target summed over agents, the mean squared TD error over
every step, `clip_by_global_norm(10)` then RAdam 5e-5. Both sample 32 sequences from the same
buffer (roofline.fused_programs, the authors' SMAX 3m settings, hidden 64) and update.

Each form is timed as a program of one step, and as a scan of 8 steps (the fused trainer's
epochs, as both trainers run them); the calls alternate, so that a noisy machine slows both
alike. It answers for the update only: the rollouts and the rest of a training iteration are
not in it (docs/benchmarks.md, "Against JaxMARL").
"""
from __future__ import annotations

import argparse
import functools
from pathlib import Path
import sys

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))


def jaxmarl_form(num_agents: int, actions: int, hidden: int, obs_dim: int, batch: int):
    """(initial state, step(state, buffer, key) -> (state, loss)) in the form described above."""
    import flax.linen as nn
    import jax
    import jax.numpy as jnp
    import optax

    class Recurrence(nn.Module):
        @functools.partial(nn.scan, variable_broadcast="params", in_axes=0, out_axes=0, split_rngs={"params": False})
        @nn.compact
        def __call__(self, h, x):
            ins, resets = x
            h = jnp.where(resets[:, None], jnp.zeros_like(h), h)
            return nn.GRUCell(ins.shape[-1])(h, ins)

    class QNet(nn.Module):
        @nn.compact
        def __call__(self, h, obs, dones):
            e = nn.relu(nn.Dense(hidden)(obs))
            h, e = Recurrence()(h, (e, dones))
            return h, nn.Dense(actions)(e)

    net = QNet()
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, hidden)), jnp.zeros((1, 1, obs_dim)),
                      jnp.zeros((1, 1), bool))
    tx = optax.chain(optax.clip_by_global_norm(10.0), optax.radam(5e-5))
    apply = jax.vmap(net.apply, in_axes=(None, 0, 0, 0))  # over agents

    def step(state, buf, key):
        params, target, opt = state
        idx = jax.random.randint(key, (batch,), 0, jnp.maximum(buf.size, 1))
        b = {k: v[idx] for k, v in buf.data.items()}  # [B, T, ...]
        ids = jnp.broadcast_to(jnp.eye(num_agents), b["obs"].shape[:3] + (num_agents,))
        obs = jnp.moveaxis(jnp.concatenate([b["obs"], ids], -1), (2, 1), (0, 1))  # [N, T, B, F]
        dones = jnp.broadcast_to(b["first"][None], (num_agents, *b["first"].shape)).swapaxes(1, 2)
        act = jnp.moveaxis(b["action"], (2, 1), (0, 1))
        avail = jnp.moveaxis(b["avail"], (2, 1), (0, 1))
        rew = b["reward"].swapaxes(0, 1)
        term = b["terminated"].swapaxes(0, 1).astype(jnp.float32)
        h0 = jnp.zeros((num_agents, batch, hidden))
        _, q_target = apply(target, h0, obs, dones)

        def loss_fn(p):
            _, q = apply(p, h0, obs, dones)
            chosen = jnp.take_along_axis(q, act[..., None], -1)[..., 0]
            best = jnp.argmax(q - (1 - avail) * 1e10, -1)
            q_next = jnp.take_along_axis(q_target, best[..., None], -1)[..., 0]
            y = rew[:-1] + (1 - term[:-1]) * 0.99 * q_next.sum(0)[1:]
            return jnp.mean((chosen.sum(0)[:-1] - jax.lax.stop_gradient(y)) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt = tx.update(grads, opt, params)
        return (optax.apply_updates(params, updates), target, opt), loss

    return (params, params, tx.init(params)), step


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides of our side")
    args = ap.parse_args(argv)
    import jax
    from roofline import fused_programs, interleaved, their_config

    from decadqn_core.fused import FusedTrainer

    cfg = their_config("vdn", "3m", args.hidden, args.set)
    fn, (train, buffer, key) = fused_programs("vdn", "3m", args.hidden, args.set)["gradient step"]
    n, a = buffer.data["avail"].shape[-2:]
    state, step = jaxmarl_form(n, a, args.hidden, buffer.data["obs"].shape[-1] + n, cfg.train.batch_size)
    epochs = cfg.train.num_epochs
    trainer = FusedTrainer(cfg)

    def their_epochs(st, buf, k):
        return jax.lax.scan(lambda s, kk: step(s, buf, kk), st, jax.random.split(k, epochs))

    programs = {
        ("ours", 1): (fn.lower(train, buffer, key).compile(), (train, buffer, key)),
        ("JaxMARL form", 1): (jax.jit(step).lower(state, buffer, key).compile(), (state, buffer, key)),
        ("ours", epochs): (jax.jit(trainer._learn).lower(train, buffer, key).compile(), (train, buffer, key)),
        ("JaxMARL form", epochs): (jax.jit(their_epochs).lower(state, buffer, key).compile(), (state, buffer, key)),
    }

    med = interleaved(programs, args.reps)
    print(f"backend {jax.default_backend()}, jax {jax.__version__}; SMAX 3m VDN, hidden {args.hidden}, "
          f"batch {cfg.train.batch_size} x {cfg.train.num_steps} steps, {args.reps} alternating rounds (medians)")
    print("| program | ours (ms a step) | JaxMARL form (ms a step) | ours / JaxMARL form |")
    print("|---|---|---|---|")
    for steps in (1, epochs):
        o, j = (med[(side, steps)] / steps * 1e3 for side in ("ours", "JaxMARL form"))
        what = "one step a call" if steps == 1 else f"a scan of {steps} steps a call"
        print(f"| {what} | {o:.1f} | {j:.1f} | {o / j:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
