"""Do we compute the authors' Dec-ADQN update? Their networks, our update, one batch.

    .venv/bin/python benchmarks/authors_loss_check.py --authors PATH [--out docs/results/authors_loss_check.md]

PATH is the authors' `adqn_rnn322.py` or its folder (a benchmark input: imported from there,
never copied; it needs `make bench-deps`). Their module-level networks (`RNNQNetwork`,
`MixingNetwork`, `ScannedRNN`) are initialised at SMAX 3m's shapes (hidden 64, the
`ql_rnn_smax.yaml` mixer) and their parameters copied into ours; both then see one batch of
SMAX 3m sequences (real rollouts of random actions, several episode ends inside each).
Their two losses are written out here from `_mixer_loss_fn` / `_agent_loss_fn` (the loss
code lives inside their `make_train` closure, so it cannot be imported; what each line
follows is said beside it), and their optimizer is theirs: `optax.chain(clip_by_global_norm
(10), radam(5e-5))` applied twice, U's gradient first. Ours is `Learner.update` with
`algo.authors_code=true`, `algo.time_limit=terminal` and `algo.recurrent_reset=done`
(then `first`, ours, to show what that option changes).

Claim: with `recurrent_reset=done` the two compute the same losses, gradients and parameters
after an update, to float32 rounding. Refuted by a difference beyond it (printed per
quantity). One known difference is removed before comparing: their U embeds each
observation with its one-hot agent id; the id rows of that kernel are zeroed, so the
function is ours.
"""
from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path
import sys

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def load_authors(path: Path):
    script = (path / "adqn_rnn322.py" if path.is_dir() else path).resolve()
    if not script.exists():
        raise SystemExit(f"--authors: {script} not found")
    sys.path.insert(0, str(script.parent))
    spec = importlib.util.spec_from_file_location("authors_adqn_rnn322", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # defines the networks; main() runs only as __main__
    return mod


def our_config(extra=()):
    from decadqn_core import config as C
    from decadqn_core.presets import CONFIG_DIR

    return C.load(CONFIG_DIR / "paper" / "smax_3m.yaml", [
        "network.hidden=64", "train.num_envs=12", "train.num_steps=128", "train.batch_size=32", "train.lr=5e-5",
        "train.optimizer=radam", "train.max_grad_norm=10", "algo.authors_code=true", "algo.time_limit=terminal",
        *extra])


def real_batch(cfg, learner, key, B, T):
    """B sequences of T steps of SMAX 3m under uniformly random available actions, each from
    an episode start (their rollouts reset every env first), with each step's dones."""
    import jax
    import jax.numpy as jnp

    from decadqn_core.envs import make_env
    from decadqn_core.rollout import init_carry, make_rollout

    env = make_env(cfg.env)
    rollout = make_rollout(env, learner.model.agent, cfg, T)
    k_init, k_params, k_roll = jax.random.split(key, 3)
    carry = init_carry(env, learner.model.agent, k_init, B)
    params = learner.model.agent.init(k_params, env.spec.obs_shape)
    _, rec, _ = jax.jit(rollout)(params, carry, 0, 1.0, k_roll)  # eps 1: uniform over available actions
    batch = {k: jnp.swapaxes(rec[k], 0, 1) for k in ("obs", "state", "avail", "first", "action", "reward",
                                                     "terminated", "truncated", "valid")}
    batch["h0_agents"] = jnp.zeros((B, env.spec.num_agents, cfg.network.hidden))
    from decadqn_core.update import critic_hidden_size
    batch["h0_critic"] = jnp.zeros((B, critic_hidden_size(learner)))
    batch["param_version"] = jnp.zeros((B,), jnp.int32)
    return env, batch


def agent_dead(batch, stop_action: int = 4):
    """[B, T, N] whether each ally has only `stop` (SMAX action 4) available: a dead unit."""
    avail = batch["avail"]
    return (avail.sum(-1) == 1) & avail[..., stop_action]


def copy_params(theirs_agent, theirs_mixer, n_obs: int):
    """Their trees in our names (the id rows of their U's observation kernel dropped: they are
    zeroed in theirs before use)."""
    a = theirs_agent["params"]
    agent = {"params": {"obs_embedder": {"dense": a["Dense_0"]},
                        "rnn": {"gru": {"cell": a["ScannedRNN_0"]["GRUCell_0"]}}, "q_head": a["Dense_1"]}}
    m = theirs_mixer["params"]
    obs = {"kernel": m["Dense_0"]["kernel"][:n_obs], "bias": m["Dense_0"]["bias"]}
    critic = {"params": {"obs_embedder": {"dense": obs}, "state_embedder": {"dense": m["Dense_1"]},
                         "action_embedder": m["Dense_2"], "rnn": {"gru": {"cell": m["ScannedRNN_0"]["GRUCell_0"]}},
                         "mixer": {"dense_0": m["Dense_3"], "dense_1": m["Dense_4"], "out": m["Dense_5"]}}}
    return {"agent": agent, "critic": critic}


def their_update(mod, nets, params, target, batch, gamma, lr, clip, per_agent_dones=True):
    """Their losses (adqn_rnn322.py `_mixer_loss_fn`, `_agent_loss_fn`), gradients and their
    two apply_gradients, on their parameter trees {'agent', 'mixer'}."""
    import jax
    import jax.numpy as jnp
    import optax

    network, mixer = nets
    T, B, N = batch["obs"].shape[1], batch["obs"].shape[0], batch["obs"].shape[2]
    A = batch["avail"].shape[-1]
    tm = lambda x: jnp.swapaxes(x, 0, 1)
    ids = jnp.broadcast_to(jnp.eye(N), (T, B, N, N))
    obs = jnp.concatenate([tm(batch["obs"]), ids], -1)  # CTRolloutManager appends the one-hot id
    _obs = jnp.moveaxis(obs, 2, 0)  # batchify: (N, T, B, obs)
    done_all = tm(batch["terminated"] | batch["truncated"])  # dones["__all__"]: the step ended the episode
    dead = tm(agent_dead(batch))
    # Their per-agent `dones`: the episode's end, or (SMAX) the agent dead after the step.
    nxt_dead = jnp.concatenate([dead[1:], dead[-1:]], 0)
    agent_done = done_all[..., None] | (nxt_dead & per_agent_dones)
    _dones = jnp.moveaxis(agent_done, 2, 0).astype(jnp.float32)
    _actions = jnp.moveaxis(tm(batch["action"]), 2, 0)
    _avail = jnp.moveaxis(tm(batch["avail"]), 2, 0).astype(jnp.float32)
    reward = tm(batch["reward"])
    state = tm(batch["state"])
    H = network.hidden_dim
    init_hs = mod.ScannedRNN.initialize_carry(H, N, B)
    mixer_hs = mod.ScannedRNN.initialize_carry(H * N + 256, B)
    onehot = lambda u: jnp.concatenate([jax.nn.one_hot(u[i], A) for i in range(N)], -1)  # (T, B, N*A)

    def agents(p):
        return jax.vmap(network.apply, in_axes=(None, 0, 0, 0))(p, init_hs, _obs, _dones)[1]

    def target_y(p):
        q = agents(p["agent"])
        greedy = jnp.argmax(q - (1 - _avail) * 1e10, -1)
        _, q_next = mixer.apply(target["mixer"], mixer_hs, _obs, state, onehot(greedy), done_all)
        return reward[:-1] + (1 - done_all[:-1]) * gamma * q_next[1:]

    def mixer_loss(p):
        y = target_y(p)
        _, u = mixer.apply(p["mixer"], mixer_hs, _obs, state, onehot(_actions), done_all)
        return jnp.mean((u[:-1] - jax.lax.stop_gradient(y)) ** 2)

    def agent_loss(p):
        q = agents(p["agent"])
        chosen = jnp.take_along_axis(q, _actions[..., None], -1)[..., 0][:, :-1]
        return jnp.mean((chosen - jax.lax.stop_gradient(target_y(p))) ** 2)

    lm, gm = jax.value_and_grad(mixer_loss)(params)
    la, ga = jax.value_and_grad(agent_loss)(params)
    gm = {"agent": jax.tree_util.tree_map(jnp.zeros_like, gm["agent"]), "mixer": gm["mixer"]}
    ga = {"agent": ga["agent"], "mixer": jax.tree_util.tree_map(jnp.zeros_like, ga["mixer"])}
    tx = optax.chain(optax.clip_by_global_norm(clip), optax.radam(learning_rate=lr))
    opt = tx.init(params)
    new = params
    for g in (gm, ga):  # train_state.apply_gradients, mixer's first
        upd, opt = tx.update(g, opt, new)
        new = optax.apply_updates(new, upd)
    return {"loss_u": lm, "loss_q": la, "grad_critic": gm["mixer"], "grad_agent": ga["agent"], "params": new}


def max_diff(a, b) -> float:
    import jax
    import numpy as np
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in zip(la, lb))


def scale(a) -> float:
    import jax
    import numpy as np
    return max(float(np.max(np.abs(np.asarray(x)))) for x in jax.tree_util.tree_leaves(a))


def compare(mod, cfg, key, B, T) -> tuple[list[tuple[str, float, float]], int]:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from decadqn_core.algos import common as CM
    from decadqn_core.envs import make_env
    from decadqn_core.update import build

    learner = build(cfg, make_env(cfg.env).spec)
    env, batch = real_batch(cfg, learner, key, B, T)
    spec = env.spec
    N, A, obs_dim = spec.num_agents, spec.num_actions, spec.obs_shape[0]
    network = mod.RNNQNetwork(action_dim=A, hidden_dim=cfg.network.hidden)
    mixer = mod.MixingNetwork(cfg.network.hidden, cfg.algo.mixer_embed_dim, cfg.network.critic_init_scale, N)
    k1, k2 = jax.random.split(jax.random.PRNGKey(7))
    H = cfg.network.hidden
    pa = network.init(k1, mod.ScannedRNN.initialize_carry(H, 1), jnp.zeros((1, 1, obs_dim + N)), jnp.zeros((1, 1)))
    pm = mixer.init(k2, mod.ScannedRNN.initialize_carry(H * N + 256, 1), jnp.zeros((N, 1, 1, obs_dim + N)),
                    jnp.zeros((1, 1, spec.state_shape[0])), jnp.zeros((1, 1, A * N)), jnp.zeros((1, 1)))
    pm["params"]["Dense_0"]["kernel"] = pm["params"]["Dense_0"]["kernel"].at[obs_dim:].set(0.0)
    theirs = {"agent": pa, "mixer": pm}
    # A target one update old: a copy moved a little, so that online and target differ.
    target = jax.tree_util.tree_map(lambda x: x * 0.9, theirs)
    t = cfg.train
    ref = jax.jit(lambda p, tg, bt: their_update(mod, (network, mixer), p, tg, bt, t.gamma, t.lr, t.max_grad_norm,
                                                 True))(theirs, target, batch)
    state = learner.init(jax.random.PRNGKey(0))
    ours_params = copy_params(pa, pm, obs_dim)
    state = state.replace(params=ours_params, target=copy_params(target["agent"], target["mixer"], obs_dim),
                          opt_state=learner.optimizer.init(ours_params))

    def our_losses(p):
        tm = CM.loss_view(cfg, CM.time_major(batch))
        return learner.algorithm.loss(learner.model, p, state.target, tm)

    (_, metrics), grads = jax.jit(jax.value_and_grad(our_losses, has_aux=True))(state.params)
    new_state, _ = jax.jit(learner.update)(state, batch, jax.random.PRNGKey(1))
    theirs_new = copy_params(ref["params"]["agent"], ref["params"]["mixer"], obs_dim)
    rows = [("loss U", float(metrics["loss_u"]), abs(float(metrics["loss_u"]) - float(ref["loss_u"]))),
            ("loss Q (agents' mean)", float(jnp.sum(metrics["loss_q"])),
             abs(float(jnp.sum(metrics["loss_q"])) - float(ref["loss_q"]))),
            ("gradient of U", scale(grads["critic"]),
             max_diff(grads["critic"], copy_params(pa, ref["grad_critic"], obs_dim)["critic"])),
            ("gradient of the agents", scale(grads["agent"]),
             max_diff(grads["agent"], copy_params(ref["grad_agent"], pm, obs_dim)["agent"])),
            ("U after the update", scale(new_state.params["critic"]),
             max_diff(new_state.params["critic"], theirs_new["critic"])),
            ("agents after the update", scale(new_state.params["agent"]),
             max_diff(new_state.params["agent"], theirs_new["agent"]))]
    deaths = int(np.asarray(agent_dead(batch)).any(-1).sum())
    return rows, deaths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--authors", type=Path, required=True)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--batch", type=int, default=96)
    ap.add_argument("--steps", type=int, default=128)
    args = ap.parse_args(argv)
    import jax
    mod = load_authors(args.authors)
    lines = ["# Our update against the authors' (SMAX 3m, hidden 64, their networks and optimizer)", "",
             f"Made by `python benchmarks/authors_loss_check.py {' '.join(argv or sys.argv[1:])}` (the claim and what "
             "refutes it: the script's docstring). Ours: `algo.authors_code=true`, `algo.time_limit=terminal`.", ""]
    for reset in ("done", "first"):
        rows, deaths = compare(mod, our_config([f"algo.recurrent_reset={reset}"]), jax.random.PRNGKey(3),
                               args.batch, args.steps)
        what = ("theirs: the episode's dones for U, each agent's own (its death) for the agents" if reset == "done"
                else "ours: resets at an episode's first step, the difference the option removes")
        lines += [f"## Ours with `algo.recurrent_reset={reset}` ({what})", "",
                  f"{args.batch} sequences of {args.steps} steps of SMAX 3m, random actions; {deaths} steps with "
                  "a dead ally.", "",
                  "| quantity | ours (value or largest entry) | largest difference to theirs |", "|---|---|---|"]
        lines += [f"| {name} | {value:.6g} | {diff:.3g} |" for name, value, diff in rows]
        lines.append("")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
