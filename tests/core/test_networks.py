"""Recurrent plumbing of the agent network and the critic: resets on `first`, burn-in, the
counterfactual action of U, and where gradients may and may not flow."""

from helpers import learner_for, matrix_cfg, random_batch
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from decadqn_core import config as C
from decadqn_core.algos import common as AC
from decadqn_core.algos.dec_adqn import critic_values
from decadqn_core.networks.agent import AgentNetwork, AgentQ
from decadqn_core.optim import clip_by_norm_per_agent
from decadqn_core.update import critic_hidden_size


def _agent(N=2):
    net = AgentNetwork(AgentQ("vector", 8, 4, 3), N)
    return net, net.init(jax.random.PRNGKey(0), (5,))


def test_first_resets_the_recurrent_state_inside_a_sequence():
    net, params = _agent()
    T, B, N = 6, 2, 2
    obs = jax.random.normal(jax.random.PRNGKey(1), (T, B, N, 5))
    first = jnp.zeros((T, B), bool).at[3].set(True)
    h0 = jax.random.normal(jax.random.PRNGKey(2), (B, N, 8))
    _, q = net.apply(params, h0, obs, first)
    # After the reset only obs[3:] matters: the same as a fresh start on obs[3:].
    _, q_fresh = net.apply(params, jnp.zeros((B, N, 8)), obs[3:], jnp.ones((3, B), bool).at[1:].set(False))
    np.testing.assert_allclose(np.asarray(q[3:]), np.asarray(q_fresh), atol=1e-6)
    _, q_other = net.apply(params, h0 * 5, obs.at[:3].set(7.0), first)
    np.testing.assert_allclose(np.asarray(q[3:]), np.asarray(q_other[3:]), atol=1e-6)
    assert not np.allclose(np.asarray(q[:3]), np.asarray(q_other[:3]))


def test_independent_agents_have_independent_parameters():
    net, params = _agent()
    obs = jnp.ones((1, 1, 2, 5))
    _, q = net.apply(params, jnp.zeros((1, 2, 8)), obs, jnp.ones((1, 1), bool))
    assert not np.allclose(np.asarray(q[0, 0, 0]), np.asarray(q[0, 0, 1]))
    assert jax.tree_util.tree_leaves(params)[0].shape[0] == 2


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_burn_in_warms_the_state_without_gradient():
    cfg = matrix_cfg(burn_in=2, num_steps=4)
    learner, spec = learner_for(cfg)
    state = learner.init(jax.random.PRNGKey(0))
    batch = random_batch(spec, 3, 7, jax.random.PRNGKey(1), critic_hidden_size(learner), 8)
    model = learner.model
    tm = AC.time_major(batch)
    q = AC.agent_q(model, state.params["agent"], tm)
    _, q_full = model.agent.apply(state.params["agent"], tm["h0_agents"], tm["obs"], tm["first"])
    np.testing.assert_allclose(np.asarray(q), np.asarray(q_full[2:]), atol=1e-6)

    def total(obs):
        return jnp.sum(AC.agent_q(model, state.params["agent"], dict(tm, obs=obs)))

    g = np.asarray(jax.grad(total)(tm["obs"]))
    assert np.all(g[:2] == 0.0), "burn-in steps must not receive gradient"
    assert np.any(g[2:] != 0.0)
    # Yet the burn-in observations do shape the values that follow.
    q2 = AC.agent_q(model, state.params["agent"], dict(tm, obs=tm["obs"].at[:2].add(3.0)))
    assert not np.allclose(np.asarray(q), np.asarray(q2))


def _critic_setup(action_into_rnn):
    cfg = matrix_cfg()
    cfg = C.replace(cfg, network={"action_into_rnn": action_into_rnn})
    learner, spec = learner_for(cfg)
    state = learner.init(jax.random.PRNGKey(0))
    batch = random_batch(spec, 2, 5, jax.random.PRNGKey(3), critic_hidden_size(learner), 8)
    return learner, state, AC.time_major(batch)


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_counterfactual_action_changes_u_only_at_its_step():
    for into_rnn in (False, True):
        learner, state, tm = _critic_setup(into_rnn)
        model = learner.model
        u, u_alt_same = critic_values(model, state.params["critic"], tm, tm["action"])
        np.testing.assert_allclose(np.asarray(u), np.asarray(u_alt_same), atol=1e-6)
        alt = tm["action"].at[2].set((tm["action"][2] + 1) % 3)
        _, u_alt = critic_values(model, state.params["critic"], tm, alt)
        diff = np.abs(np.asarray(u_alt) - np.asarray(u)) > 1e-7
        assert diff[2].all() and not diff[[0, 1, 3, 4]].any(), into_rnn
        # The taken action at t enters the history only when it is fed to the RNN.
        tm2 = dict(tm, action=alt)
        u_hist, _ = critic_values(model, state.params["critic"], tm2, tm["action"])
        later_changed = np.abs(np.asarray(u_hist[3:]) - np.asarray(u[3:])) > 1e-7
        assert later_changed.any() == into_rnn


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_dec_adqn_agents_gradient_ignores_online_critic():
    learner, state, tm = _critic_setup(False)
    model = learner.model
    loss = lambda p: learner.algorithm.loss(model, p, state.target, tm)[0]
    g1 = jax.grad(loss)(state.params)
    perturbed = dict(state.params, critic=jax.tree_util.tree_map(lambda x: x + 0.3, state.params["critic"]))
    g2 = jax.grad(loss)(perturbed)
    for a, b in zip(jax.tree_util.tree_leaves(g1["agent"]), jax.tree_util.tree_leaves(g2["agent"])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    # ...while U's own gradient does depend on it.
    diffs = [not np.allclose(np.asarray(a), np.asarray(b)) for a, b in
             zip(jax.tree_util.tree_leaves(g1["critic"]), jax.tree_util.tree_leaves(g2["critic"]))]
    assert any(diffs)


def test_per_agent_clip_keeps_agents_apart():
    tx = clip_by_norm_per_agent(1.0)
    g = {"w": jnp.asarray([[30.0, 40.0], [0.3, 0.4]])}  # agent 0 norm 50, agent 1 norm 0.5
    out, _ = tx.update(g, tx.init(g))
    np.testing.assert_allclose(np.asarray(out["w"]), [[0.6, 0.8], [0.3, 0.4]], rtol=1e-6)
    joint, _ = optax.clip_by_global_norm(1.0).update(g, optax.EmptyState())
    assert np.asarray(joint["w"])[1, 0] < 0.01  # a joint clip would have shrunk agent 1


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_target_networks_follow_every_interval_times_epochs_steps():
    cfg = matrix_cfg(target_update_interval=3, num_epochs=2)
    learner, spec = learner_for(cfg)
    state = learner.init(jax.random.PRNGKey(0))
    batch = random_batch(spec, 4, 5, jax.random.PRNGKey(1), critic_hidden_size(learner), 8, first_every=1)
    update = jax.jit(learner.update)
    leaf = lambda tree: np.asarray(jax.tree_util.tree_leaves(tree["agent"])[0])
    initial_target = leaf(state.target)
    for step in range(1, 7):
        state, _ = update(state, batch, jax.random.PRNGKey(step))
        if step < 6:
            np.testing.assert_array_equal(leaf(state.target), initial_target)
    np.testing.assert_array_equal(leaf(state.target), leaf(state.params))
    assert int(state.grad_steps) == 6


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_shared_agents_are_one_network_told_apart_by_their_id():
    N, D, H, A = 3, 5, 8, 4
    shared = AgentNetwork(AgentQ("vector", H, 4, A), N, shared=True, agent_id=True)
    params = shared.init(jax.random.PRNGKey(0), (D,))
    kernel = params["params"]["obs_embedder"]["dense"]["kernel"]
    assert kernel.shape == (D + N, H)  # one set, no agent axis; the id is N more inputs
    obs = jnp.ones((1, 1, N, D))
    h0 = jnp.zeros((1, N, H))
    _, q = shared.apply(params, h0, obs, jnp.ones((1, 1), bool))
    assert not np.allclose(np.asarray(q[0, 0, 0]), np.asarray(q[0, 0, 1]))
    # The id is exactly what differs: agent i's values are those of the network on [obs, e_i].
    e1 = jnp.concatenate([obs[:, :, 1], jnp.eye(N)[1][None, None]], -1)
    _, q1 = shared.module.apply(params, h0[:, 1], e1, jnp.ones((1, 1), bool))
    np.testing.assert_allclose(np.asarray(q[:, :, 1]), np.asarray(q1), atol=1e-6)
    # Without the id, agents with the same observation and history act alike.
    plain = AgentNetwork(AgentQ("vector", H, 4, A), N, shared=True)
    p2 = plain.init(jax.random.PRNGKey(0), (D,))
    _, q2 = plain.apply(p2, h0, obs, jnp.ones((1, 1), bool))
    np.testing.assert_allclose(np.asarray(q2[0, 0, 0]), np.asarray(q2[0, 0, 1]), atol=1e-6)


def test_image_agents_get_the_id_as_constant_channels():
    N = 2
    net = AgentNetwork(AgentQ("image", 8, 4, 6), N, shared=True, agent_id=True)
    params = net.init(jax.random.PRNGKey(0), (5, 5, 30))
    assert params["params"]["obs_embedder"]["conv_0"]["kernel"].shape == (3, 3, 30 + N, 4)
    x = net.with_id(jnp.zeros((1, 1, N, 5, 5, 30)))
    np.testing.assert_array_equal(np.asarray(x[0, 0, 1, 2, 3, 30:]), [0.0, 1.0])


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_joint_optimizer_option_clips_u_and_the_agents_together():
    # A huge eps makes Adam's step proportional to the (clipped) gradient, so the clip shows.
    def agent_step(joint: bool):
        cfg = matrix_cfg(adam_eps=1e6, max_grad_norm=1.0)
        cfg = C.replace(cfg, algo={"joint_optimizer": joint})
        learner, _ = learner_for(cfg)
        params = learner.init(jax.random.PRNGKey(0)).params
        grads = jax.tree_util.tree_map(lambda x: jnp.full_like(x, 0.01), params)
        grads["critic"] = jax.tree_util.tree_map(lambda x: jnp.full_like(x, 100.0), params["critic"])
        updates, _ = learner.optimizer.update(grads, learner.optimizer.init(params), params)
        return float(optax.global_norm(updates["agent"]))

    separate, joint = agent_step(False), agent_step(True)
    # Separate (default): U's large gradient does not shrink the agents' step; the authors'
    # single clip does.
    assert joint < 1e-3 * separate
