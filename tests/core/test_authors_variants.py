"""The authors' choices (kadkola08/JaxMARLADQN: adqn_rnn322.py, qplex_rnn2.py) as named
options, each checked to do what it says, on the climbing game's small networks."""
from __future__ import annotations

import dataclasses

from helpers import CLIMB, learner_for, random_batch
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from decadqn_core import config as C
from decadqn_core.algos import common as CM
from decadqn_core.algos import dec_adqn
from decadqn_core.update import critic_hidden_size


def cfg_of(algo="dec_adqn", network=None, **algo_keys):
    return C.from_dict({
        "env": {"name": "matrix_game", "payoff": CLIMB, "rew_shaping_horizon": 0},
        "network": {"hidden": 8, "mixer_layers": 2, "action_into_rnn": True, **(network or {})},
        "algo": {"name": algo, **algo_keys},
        "train": {"total_timesteps": 20000, "num_envs": 4, "num_steps": 4, "buffer_size": 64, "batch_size": 8,
                  "learning_starts": 0, "lr": 1e-2, "lr_linear_decay": False, "num_epochs": 1, "test_interval": 0,
                  "optimizer": "radam"}})


def batch_for(learner, spec, seed=0, T=6, B=8):
    hidden = learner.model.cfg.network.hidden
    return random_batch(spec, B, T, jax.random.PRNGKey(seed), critic_hidden_size(learner), hidden)


def test_one_switch_sets_every_variant_and_an_explicit_key_still_wins():
    cfg = cfg_of(authors_code=True)
    assert (cfg.network.critic_init, cfg.algo.target_u_history, cfg.algo.authors_optimizer, cfg.algo.qplex_init,
            cfg.algo.qplex_target_max, cfg.algo.loss_norm, cfg.algo.recurrent_reset, cfg.algo.time_limit) == (
        "authors", "greedy", True, "authors", "online", "mean", "done", "terminal")
    assert cfg_of(authors_code=True, target_u_history="taken").algo.target_u_history == "taken"
    plain = cfg_of()
    assert (plain.network.critic_init, plain.algo.target_u_history, plain.algo.authors_optimizer,
            plain.algo.qplex_init, plain.algo.qplex_target_max, plain.algo.recurrent_reset, plain.algo.time_limit) == (
        "ours", "taken", False, "reference", "target", "first", "masked")
    with pytest.raises(C.ConfigError, match="algo.authors_optimizer"):
        cfg_of(authors_optimizer=True, joint_optimizer=True)


def _dense_kernels(tree, skip=("rnn",)):
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in flat
            if jax.tree_util.keystr(p).endswith("['kernel']") and not any(s in jax.tree_util.keystr(p) for s in skip)}


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_the_authors_u_starts_orthogonal_at_0_001_with_the_observation_bias_at_1():
    learner, spec = learner_for(cfg_of(network={"critic_init": "authors"}))
    critic = learner.init(jax.random.PRNGKey(0)).params["critic"]["params"]
    kernels = _dense_kernels(critic)
    assert len(kernels) == 6  # obs, state and action embedders, two hidden mixer layers and the output
    for name, k in kernels.items():
        s = np.linalg.svd(k, compute_uv=False)
        np.testing.assert_allclose(s, 0.001, rtol=1e-4, err_msg=name)  # orthogonal, scaled
    assert np.all(np.asarray(critic["obs_embedder"]["dense"]["bias"]) == 1.0)
    for name in ("state_embedder", "action_embedder"):
        bias = critic[name]["dense"]["bias"] if name == "state_embedder" else critic[name]["bias"]
        assert np.all(np.asarray(bias) == 0.0)
    # So U starts almost constant over inputs; ours does not.
    ours, _ = learner_for(cfg_of())
    spreads = []
    for lrn in (learner, ours):
        state = lrn.init(jax.random.PRNGKey(0))
        tm = CM.time_major(batch_for(lrn, spec))
        u, _ = jax.jit(lambda c, b, m=lrn.model: dec_adqn.critic_values(m, c, b, None))(state.params["critic"], tm)
        spreads.append(float(jnp.std(u)))
    assert spreads[0] < 1e-3 < spreads[1], spreads


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_the_greedy_history_target_runs_u_on_the_greedy_joint_actions():
    cfg = cfg_of(target_u_history="greedy")
    learner, spec = learner_for(cfg)
    state = learner.init(jax.random.PRNGKey(1))
    target = jax.tree_util.tree_map(lambda x: x + 0.05, state.params)  # a target that differs
    tm = CM.time_major(batch_for(learner, spec, seed=3))
    _, metrics = jax.jit(lambda p, tg, b: learner.algorithm.loss(learner.model, p, tg, b))(state.params, target, tm)
    # By hand: the online agents' greedy joint action at every step, U_target run on it.
    q = CM.agent_q(learner.model, state.params["agent"], tm)
    pi = CM.greedy(q, tm["avail"])
    _, u_pi, _ = learner.model.critic.apply(target["critic"], tm["h0_critic"], tm["obs"], tm["state"], pi, None,
                                            tm["first"])
    w = CM.window(tm, 0)
    y = CM.bellman_target(w, u_pi, cfg.train.gamma)
    np.testing.assert_allclose(metrics["target_mean"], CM.masked_mean(y, CM.td_mask(w)), rtol=1e-5)
    taken = dataclasses.replace(learner.model, cfg=cfg_of())
    _, ours = jax.jit(lambda p, tg, b: learner.algorithm.loss(taken, p, tg, b))(state.params, target, tm)
    assert abs(float(ours["target_mean"]) - float(metrics["target_mean"])) > 1e-4  # the history matters here


def test_the_authors_loss_norm_reaches_the_loss_of_a_learner():
    # The same params, target and batch: plain MSE for U is twice ours; each agent's term is
    # MSE_i / N against our MSE_i / 2 (N = 2 on the climbing game: equal here, so the total
    # differs by U's term alone).
    learner, spec = learner_for(cfg_of(loss_norm="mean"))
    state = learner.init(jax.random.PRNGKey(1))
    tm = CM.time_major(batch_for(learner, spec, seed=5))
    theirs = jax.jit(lambda p, b: learner.algorithm.loss(learner.model, p, state.target, b))(state.params, tm)
    ours_model = dataclasses.replace(learner.model, cfg=cfg_of())
    ours = jax.jit(lambda p, b: learner.algorithm.loss(ours_model, p, state.target, b))(state.params, tm)
    np.testing.assert_allclose(theirs[1]["loss_u"], 2 * ours[1]["loss_u"], rtol=1e-5)
    np.testing.assert_allclose(theirs[1]["loss_q"], ours[1]["loss_q"] * 2 / spec.num_agents, rtol=1e-5)
    np.testing.assert_allclose(theirs[0] - ours[0], ours[1]["loss_u"], rtol=1e-4)
    with pytest.raises(C.ConfigError, match="algo.loss_norm"):
        cfg_of(loss_norm="sum")


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_the_authors_optimizer_is_one_radam_state_applied_twice():
    learner, spec = learner_for(cfg_of(authors_optimizer=True))
    assert learner.two_pass
    state = learner.init(jax.random.PRNGKey(2))
    batch = batch_for(learner, spec, seed=4)
    new, _ = jax.jit(learner.update)(state, batch, jax.random.PRNGKey(0))
    # By hand: one clip+RAdam chain over both networks, U's gradient first, then the agents'.
    tm = CM.time_major(batch)
    grads = jax.jit(jax.grad(lambda p: learner.algorithm.loss(learner.model, p, state.target, tm)[0]))(state.params)
    t = learner.model.cfg.train
    opt = optax.chain(optax.clip_by_global_norm(t.max_grad_norm), optax.radam(t.lr, eps=t.adam_eps))
    params, s = state.params, opt.init(state.params)
    zeros = lambda tree: jax.tree_util.tree_map(jnp.zeros_like, tree)
    step = jax.jit(lambda part, s, params: (lambda u, s2: (optax.apply_updates(params, u), s2))(
        *opt.update(part, s, params)))
    for part in ({"agent": zeros(grads["agent"]), "critic": grads["critic"]},
                 {"agent": grads["agent"], "critic": zeros(grads["critic"])}):
        params, s = step(part, s, params)
    for a, b in zip(jax.tree_util.tree_leaves(new.params), jax.tree_util.tree_leaves(params)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
    counts = [int(x) for x in jax.tree_util.tree_leaves(new.opt_state) if np.ndim(x) == 0]
    assert counts and all(c == 2 for c in counts), counts  # the step count advanced twice
    ours, _ = learner_for(cfg_of())
    other, _ = jax.jit(ours.update)(ours.init(jax.random.PRNGKey(2)), batch, jax.random.PRNGKey(0))
    assert not all(np.allclose(a, b) for a, b in zip(jax.tree_util.tree_leaves(other.params),
                                                      jax.tree_util.tree_leaves(new.params)))


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_the_authors_qplex_starts_orthogonal_at_1_with_zero_biases():
    learner, _ = learner_for(cfg_of("qplex", qplex_init="authors"))
    mixer = learner.init(jax.random.PRNGKey(0)).params["critic"]["params"]
    kernels = _dense_kernels(mixer, skip=())
    assert kernels
    for name, k in kernels.items():
        # Vmapped kernels carry a leading axis of the kernel count: each slice is orthogonal.
        for m in (k if k.ndim == 3 else k[None]):
            np.testing.assert_allclose(np.linalg.svd(m, compute_uv=False), 1.0, rtol=1e-4, err_msg=name)
    biases = [np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(mixer)[0]
              if jax.tree_util.keystr(p).endswith("['bias']")]
    assert biases and all(np.all(b == 0) for b in biases)
    reference, _ = learner_for(cfg_of("qplex"))
    ref = reference.init(jax.random.PRNGKey(0)).params["critic"]["params"]
    assert any(np.any(np.asarray(v) != 0) for p, v in jax.tree_util.tree_flatten_with_path(ref)[0]
               if jax.tree_util.keystr(p).endswith("['bias']"))


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_the_authors_qplex_target_takes_max_q_from_the_online_agents():
    online, spec = learner_for(cfg_of("qplex", qplex_target_max="online"))
    reference, _ = learner_for(cfg_of("qplex"))
    state = reference.init(jax.random.PRNGKey(5))
    tm = CM.time_major(batch_for(reference, spec, seed=6))
    loss = lambda lrn, target: float(jax.jit(lambda p, tg, b: lrn.algorithm.loss(lrn.model, p, tg, b)[0])(
        state.params, target, tm))
    # With the target agents equal to the online ones the two are the same target...
    same = {"agent": state.params["agent"], "critic": state.target["critic"]}
    assert loss(online, same) == pytest.approx(loss(reference, same), rel=1e-6)
    # ... and with other target agents only the reference's max follows them.
    moved = {"agent": jax.tree_util.tree_map(lambda x: x * 1.5, state.params["agent"]),
             "critic": state.target["critic"]}
    assert loss(online, moved) != pytest.approx(loss(reference, moved), rel=1e-6)


def test_authors_code_set_for_one_algorithm_in_per_algo_turns_every_choice_on():
    # It was read before the per_algo merge: a preset's per_algo authors_code set the flag alone.
    data = {"env": {"name": "matrix_game", "payoff": CLIMB, "rew_shaping_horizon": 0}, "network": {"hidden": 8},
            "per_algo": {"dec_adqn": {"algo": {"authors_code": True}}}}
    cfg = C.from_dict(data)
    assert (cfg.algo.authors_code, cfg.algo.authors_optimizer, cfg.network.critic_init, cfg.algo.loss_norm) == (
        True, True, "authors", "mean")
    other = C.from_dict({**data, "algo": {"name": "vdn"}})
    assert not other.algo.authors_code and other.network.critic_init == "ours"


def _episodes_batch(learner, spec, seed):
    """Episodes of 3 steps inside 6-step sequences; the second one of row 0 ends by the time
    limit, not by a decision."""
    batch = dict(batch_for(learner, spec, seed=seed))
    first = np.zeros((8, 6), bool)
    first[:, ::3] = True
    term = np.zeros((8, 6), bool)
    term[:, 2] = True
    trunc = np.zeros((8, 6), bool)
    term[0, 2], trunc[0, 2] = False, True
    batch.update(first=jnp.asarray(first), terminated=jnp.asarray(term), truncated=jnp.asarray(trunc))
    return batch


def test_done_resets_run_the_gru_from_zero_at_an_episodes_last_step_as_the_authors_training_does():
    cfg = cfg_of(recurrent_reset="done")
    learner, spec = learner_for(cfg)
    state = learner.init(jax.random.PRNGKey(0))
    tm = CM.loss_view(cfg, CM.time_major(_episodes_batch(learner, spec, seed=7)))
    assert np.array_equal(np.asarray(tm["first"])[:, 0], [False, False, True, False, False, False])
    model, params = learner.model, state.params["agent"]
    q = CM.agent_q(model, params, tm)
    # At the last step (t=2) the carry is zero and only that observation is seen; at t=3, the
    # next episode's first step, the carry is what t=2 left (acting would start from zero).
    zero = jnp.zeros_like(tm["h0_agents"])
    h2, q2 = model.agent.apply(params, zero, tm["obs"][2:3], jnp.ones((1, 8), bool))
    np.testing.assert_allclose(q[2], q2[0], rtol=1e-5, atol=1e-6)
    _, q3 = model.agent.apply(params, h2, tm["obs"][3:4], jnp.zeros((1, 8), bool))
    np.testing.assert_allclose(q[3], q3[0], rtol=1e-5, atol=1e-6)
    ours = CM.agent_q(model, params, CM.time_major(_episodes_batch(learner, spec, seed=7)))
    assert float(jnp.max(jnp.abs(ours[3] - q[3]))) > 1e-3  # ours resets at t=3 instead
    np.testing.assert_allclose(ours[:2], q[:2], rtol=1e-6)  # before any end, the same


@pytest.mark.parametrize("algo", ["dec_adqn", "vdn"])
def test_a_time_limit_as_terminal_adds_that_step_with_target_r(algo):
    base = cfg_of(algo)
    terminal = cfg_of(algo, time_limit="terminal")
    learner, spec = learner_for(base)
    batch = _episodes_batch(learner, spec, seed=8)
    tm = CM.time_major(batch)
    w0, w1 = CM.window(CM.loss_view(base, tm), 0), CM.window(CM.loss_view(terminal, tm), 0)
    m0, m1 = np.asarray(CM.td_mask(w0)), np.asarray(CM.td_mask(w1))
    assert m0[2, 0] == 0 and m1[2, 0] == 1 and (m1.sum() - m0.sum()) == 1
    y = np.asarray(CM.bellman_target(w1, jnp.full((6, 8), 100.0), 0.9))
    assert y[2, 0] == pytest.approx(float(batch["reward"][0, 2]))  # no bootstrap from the reset observation
    assert y[1, 0] == pytest.approx(float(batch["reward"][0, 1]) + 90.0)
    if algo != "dec_adqn":
        return  # the view is every algorithm's; one of them through the update is enough (compiles)
    # Through the one update: the TD steps counted there grow by that step. (Jitted: run
    # eagerly, each of its ops is a compile of its own, about twice the time in all.)
    state = learner.init(jax.random.PRNGKey(0))
    _, metrics0 = jax.jit(learner.update)(state, batch, jax.random.PRNGKey(1))
    lt, _ = learner_for(terminal)
    _, metrics1 = jax.jit(lt.update)(state, batch, jax.random.PRNGKey(1))
    if "td_steps" in metrics0:
        assert float(metrics1["td_steps"]) == float(metrics0["td_steps"]) + 1
    assert float(metrics1["loss"]) != float(metrics0["loss"])


def test_done_resets_an_agent_left_without_a_choice_at_every_step_from_its_death_on():
    # SMAX's dead ally keeps one action (stop); the authors' agents reset on their own dones.
    cfg = cfg_of(recurrent_reset="done")
    learner, spec = learner_for(cfg)
    batch = _episodes_batch(learner, spec, seed=9)
    avail = np.ones((8, 6, spec.num_agents, spec.num_actions), bool)
    avail[0, 1:3, 1, 1:] = False  # agent 1 of row 0 dies in step 0; its episode ends at step 2
    batch["avail"] = jnp.asarray(avail)
    tm = CM.loss_view(cfg, CM.time_major(batch))
    resets = np.asarray(CM.agent_resets(tm))[:, 0]  # [T, N] for row 0
    assert np.array_equal(resets[:, 0], [False, False, True, False, False, False])  # the episode ends at 2
    assert np.array_equal(resets[:, 1], [True, True, True, False, False, False])  # dead after steps 0 and 1
    state = learner.init(jax.random.PRNGKey(0))
    q = CM.agent_q(learner.model, state.params["agent"], tm)
    # Agent 1 at step 1 sees only that step's observation from a zero carry.
    zero = jnp.zeros((1, spec.num_agents, cfg.network.hidden))
    _, q1 = learner.model.agent.apply(state.params["agent"], zero, tm["obs"][1:2, :1], jnp.ones((1, 1), bool))
    np.testing.assert_allclose(q[1, 0, 1], q1[0, 0, 1], rtol=1e-5, atol=1e-6)
    assert np.array_equal(np.asarray(CM.agent_resets(CM.loss_view(cfg_of(), CM.time_major(batch)))),
                          np.asarray(batch["first"]).T)  # ours: the episode's first steps only


def test_the_authors_qplex_is_its_own_script_and_an_own_mixer_optimizer_needs_a_mixer():
    """qplex_rnn2.py resets its GRUs on the stored previous-step dones (as acting does), cuts
    its target with them, and gives the mixer its own RAdam and clip; adqn_rnn322.py does none
    of the three."""
    q = cfg_of("qplex", authors_code=True).algo
    assert (q.recurrent_reset, q.done_mask, q.mixer_optimizer, q.time_limit, q.qplex_init) == (
        "first", "previous_step", "own", "terminal", "authors")
    d = cfg_of(authors_code=True).algo
    assert (d.recurrent_reset, d.done_mask, d.mixer_optimizer) == ("done", "own_step", "shared")
    with pytest.raises(C.ConfigError, match="algo.mixer_optimizer"):
        cfg_of("vdn", mixer_optimizer="own")


def test_previous_step_done_mask_bootstraps_across_an_episode_end_and_cuts_each_first_step():
    """Hand-computed: an episode ends at step 2 (terminated), the next begins at step 3, and
    step 4 ends by the time limit alone."""
    T, B = 6, 1
    first = np.zeros((T, B), bool)
    first[[0, 3]] = True
    term = np.zeros((T, B), bool)
    term[2] = True
    trunc = np.zeros((T, B), bool)
    trunc[4] = True
    tm = {"first": jnp.asarray(first), "terminated": jnp.asarray(term), "truncated": jnp.asarray(trunc),
          "valid": jnp.ones((T, B), bool), "reward": jnp.arange(T, dtype=jnp.float32)[:, None] * 10.0,
          "avail": jnp.ones((T, B, 2, 3), bool)}
    v = jnp.arange(T, dtype=jnp.float32)[:, None] + 100.0  # V_t = 100 + t
    g = 0.5

    def target_and_mask(**algo):
        w = CM.loss_view(cfg_of("qplex", **algo), tm)
        return np.asarray(CM.bellman_target(w, v, g))[:, 0], np.asarray(CM.td_mask(w))[:, 0]

    y, mask = target_and_mask()
    np.testing.assert_allclose(y, [0 + g * 101, 10 + g * 102, 20, 30 + g * 104, 40 + g * 105])
    np.testing.assert_array_equal(mask, [1, 1, 1, 1, 0])  # the time limit's step has no target
    y, mask = target_and_mask(done_mask="previous_step")
    np.testing.assert_allclose(y, [0, 10 + g * 102, 20 + g * 103, 30, 40 + g * 105])
    np.testing.assert_array_equal(mask, [1, 1, 1, 1, 1])  # theirs masks nothing


def test_an_own_mixer_optimizer_clips_the_agents_and_the_mixer_each_on_its_own():
    """RAdam's first step is momentum SGD (no adaptive term yet), so the clip shows in it: one
    clip over both lets a large mixer gradient shrink the agents' step; its own does not."""
    updates = {}
    for mode in ("shared", "own"):
        learner, _ = learner_for(cfg_of("qplex", mixer_optimizer=mode))
        params = learner.init(jax.random.PRNGKey(0)).params
        grads = {"agent": jax.tree_util.tree_map(lambda x: jnp.full_like(x, 1e-3), params["agent"]),
                 "critic": jax.tree_util.tree_map(lambda x: jnp.full_like(x, 1.0), params["critic"])}
        u, _ = learner.optimizer.update(grads, learner.optimizer.init(params), params)
        updates[mode] = (u, grads)
    lr, clip = 1e-2, learner.model.cfg.train.max_grad_norm
    u, grads = updates["own"]
    assert float(optax.global_norm(grads["agent"])) < clip < float(optax.global_norm(grads["critic"]))
    for a, g in zip(jax.tree_util.tree_leaves(u["agent"]), jax.tree_util.tree_leaves(grads["agent"])):
        np.testing.assert_allclose(a, -lr * g, rtol=1e-5)  # the agents' norm is under the clip
    assert float(optax.global_norm(u["critic"])) == pytest.approx(lr * clip, rel=1e-4)
    u, grads = updates["shared"]
    scale = clip / float(optax.global_norm(grads))
    for a, g in zip(jax.tree_util.tree_leaves(u["agent"]), jax.tree_util.tree_leaves(grads["agent"])):
        np.testing.assert_allclose(a, -lr * scale * g, rtol=1e-4)
    assert scale < 0.5
