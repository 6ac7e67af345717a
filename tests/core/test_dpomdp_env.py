"""The dpomdp environment against the exact tabular model, and the exact value of a network.

JAX episodes of a fixed deterministic policy must average to the tabular evaluator's J
(within 4 standard errors of 20k episodes); the greedy policy read off a network must be
what that network does when it acts in the environment; config errors name the field.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core.acting import select_actions
from decadqn_core.envs import make_env
from decadqn_core.envs.dpomdp import load_model
from decadqn_core.envs.dpomdp_eval import greedy_observation_tables, neural_policy, observation_histories
from decadqn_core.tabular.dapi import run_dapi
from decadqn_core.tabular.evaluation import joint_value
from decadqn_core.tabular.policy import JointPolicy
from decadqn_core.update import build

EPISODES = 20_000  # run for milliseconds; compiled as the whole suite is, most optimisation off (tests/conftest.py)


def agent_and_params(cfg, seed):
    """The trainer's agent network for cfg and random parameters of its shapes (drawn in
    numpy: compiling the network's orthogonal initialisers would cost seconds)."""
    spec = make_env(cfg.env).spec
    agent = build(cfg, spec).model.agent
    shapes = jax.eval_shape(lambda k: agent.init(k, spec.obs_shape), jax.random.PRNGKey(0))
    rng = np.random.default_rng(seed)
    return agent, jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(0, 0.5, x.shape), x.dtype), shapes)


def dpomdp_cfg(problem="dectiger", horizon=3, **network):
    return C.from_dict({"env": {"name": "dpomdp", "problem": problem, "horizon": horizon},
                        "network": {"hidden": 16, **network}, "train": {"test_interval": 0}})


def table_returns(env, model, obs_tables, key, episodes=EPISODES):
    """Undiscounted returns of `episodes` JAX episodes in which every agent follows its
    observation-history table; also the `first` / `terminated` flags of every step."""
    n, h = model.n_agents, env.spec.max_steps
    width = max(len(obs_tables[i][t]) for i in range(n) for t in range(h))
    padded = np.zeros((n, h, width), np.int32)
    for i in range(n):
        for t in range(h):
            padded[i, t, :len(obs_tables[i][t])] = obs_tables[i][t]
    padded, n_obs = jnp.asarray(padded), jnp.asarray(model.n_observations)

    def episode(k):
        k_reset, k_run = jax.random.split(k)
        state, ts = env.reset(k_reset)

        def body(c, x):
            state, ts, index, ret = c
            t, k_step = x
            actions = padded[jnp.arange(n), t, index]
            state, ts = env.step(k_step, state, actions)
            # the one-hot observation of each agent extends its observation-history index
            index = index * n_obs + jnp.argmax(ts.obs, -1)
            return (state, ts, index, ret + ts.reward), (ts.first, ts.terminated, ts.truncated)

        init = (state, ts, jnp.zeros((n,), jnp.int32), jnp.float32(0.0))
        (_, _, _, ret), flags = jax.lax.scan(body, init, (jnp.arange(h), jax.random.split(k_run, h)))
        return ret, flags

    return jax.jit(jax.vmap(episode))(jax.random.split(key, episodes))


def assert_within_4_se(returns, value):
    returns = np.asarray(returns, np.float64)
    se = returns.std(ddof=1) / np.sqrt(len(returns))
    assert abs(returns.mean() - value) < 4 * se + 1e-6, (returns.mean(), value, se)


@pytest.mark.parametrize("problem,horizon,which", [("dectiger", 3, "dapi"), ("recycling", 3, "random")])
def test_jax_episodes_average_to_the_exact_value(problem, horizon, which):
    cfg = dpomdp_cfg(problem, horizon)
    env, model = make_env(cfg.env), load_model(problem)
    rng = np.random.default_rng(3)
    policy = run_dapi(model, horizon, discount=1.0, rng=rng).policy if which == "dapi" else \
        JointPolicy.random(model, horizon, rng)
    value = joint_value(model, policy, 1.0)
    returns, (first, terminated, truncated) = table_returns(env, model, policy.observation_tables(),
                                                            jax.random.PRNGKey(1))
    assert_within_4_se(returns, value)
    # exactly `horizon` steps, ended by the task (no TD target is dropped at the horizon)
    ends = np.zeros(horizon, bool)
    ends[-1] = True
    assert np.array_equal(np.asarray(first), np.broadcast_to(ends, first.shape))
    assert np.array_equal(np.asarray(terminated), np.asarray(first)) and not np.asarray(truncated).any()


def test_reward_scale_multiplies_every_reward_and_nothing_else():
    cfg = dpomdp_cfg("dectiger", 3)
    scaled = C.replace(cfg, env={"reward_scale": 0.01})
    model = load_model("dectiger")
    tables = JointPolicy.random(model, 3, np.random.default_rng(5)).observation_tables()
    (r1, f1), (r2, f2) = (table_returns(make_env(c.env), model, tables, jax.random.PRNGKey(2), episodes=64)
                          for c in (cfg, scaled))
    np.testing.assert_allclose(np.asarray(r2), 0.01 * np.asarray(r1), rtol=1e-5)
    assert np.abs(np.asarray(r1)).max() > 1 and all(np.array_equal(a, b) for a, b in zip(f1, f2))


def test_spec_obs_and_state_encodings():
    cfg = C.from_dict({"env": {"name": "dpomdp", "problem": "broadcastChannel", "horizon": 2, "state_time": True}})
    env = make_env(cfg.env)
    assert (env.spec.num_agents, env.spec.obs_shape, env.spec.state_shape, env.spec.num_actions) == (2, (3,), (6,), 2)
    state, ts = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert np.array_equal(ts.obs, [[0, 0, 1], [0, 0, 1]])  # the start slot before any observation
    assert np.array_equal(ts.state, [0, 0, 0, 1, 1, 0])  # broadcastChannel starts in its last state; t = 0
    state, ts = jax.jit(env.step)(jax.random.PRNGKey(1), state, jnp.array([0, 0]))
    assert ts.obs[:, 2].sum() == 0 and np.array_equal(ts.obs.sum(-1), [1, 1]) and ts.state[-1] == 1  # t = 1
    assert ts.avail.all()


def test_greedy_table_of_a_network_with_a_known_action():
    """Zero output weights and a bias favouring action 1 (agent 0) and 2 (agent 1): every
    history gets that action, and the value is the constant policy's."""
    cfg = dpomdp_cfg("dectiger", 3)
    model = load_model("dectiger")
    agent, params = agent_and_params(cfg, 0)
    head = params["params"]["q_head"]
    head["kernel"] = jnp.zeros_like(head["kernel"])
    head["bias"] = jnp.asarray([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    policy = neural_policy(agent, params, model, 3)
    for i, act in enumerate((1, 2)):
        for t, table in enumerate(policy.observation_tables()[i]):
            assert np.array_equal(table, np.full(2 ** t, act))
    expected = joint_value(model, JointPolicy.constant(model, 3, [1, 2]), 1.0)
    assert joint_value(model, policy, 1.0) == pytest.approx(expected)


# seeds whose random networks act on their histories (asserted below)
@pytest.mark.parametrize("network,seed", [({"share_agent_params": True, "agent_id": True}, 4), ({}, 3)],
                         ids=["shared+id", "own"])
def test_greedy_table_is_what_the_network_does_in_the_env(network, seed):
    """A random network's table equals its step-by-step greedy acting on every history, and
    its exact value is the mean return of the network acting greedily in JAX episodes."""
    horizon = 3
    cfg = dpomdp_cfg("dectiger", horizon, **network)
    env, model = make_env(cfg.env), load_model("dectiger")
    agent, params = agent_and_params(cfg, seed)
    tables = greedy_observation_tables(agent, params, model, horizon)
    assert any(len(set(tables[i][t].tolist())) > 1 for i in range(2) for t in range(horizon)), \
        "the test needs a history-dependent policy"

    # step by step, as the trainer acts (eps = 0), on every depth-(h-1) history of both agents
    hist = observation_histories(2, horizon - 1)  # (4, 2), the same for both agents
    b = len(hist)
    h_state = agent.initial_state((b,))
    obs = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 1.0]), (b, 2, 3))
    act = jax.jit(lambda h, x, first: select_actions(agent, params, h, x, first, jnp.ones((b, 2, 3), bool), 0.0,
                                                     jax.random.PRNGKey(0)))
    for t in range(horizon):
        h_state, acts = act(h_state, obs, jnp.full((b,), t == 0))
        prefix = np.arange(b) // 2 ** (horizon - 1 - t)
        for i in range(2):
            assert np.array_equal(np.asarray(acts[:, i]), tables[i][t][prefix])
        if t + 1 < horizon:
            obs = jax.nn.one_hot(jnp.repeat(jnp.asarray(hist[:, t])[:, None], 2, 1), 3)

    if not network:
        return  # the environment run below is the same code for both parameter layouts
    # in the environment
    def episode(k):
        k_reset, k_run = jax.random.split(k)
        state, ts = env.reset(k_reset)

        def body(c, k_step):
            state, ts, h, ret = c
            k_act, k_env = jax.random.split(k_step)
            h, acts = select_actions(agent, params, h[None], ts.obs[None], ts.first[None], ts.avail[None], 0.0, k_act)
            state, ts = env.step(k_env, state, acts[0])
            return (state, ts, h[0], ret + ts.reward), None

        (_, _, _, ret), _ = jax.lax.scan(body, (state, ts, agent.initial_state(()), jnp.float32(0.0)),
                                         jax.random.split(k_run, horizon))
        return ret

    keys = jax.random.split(jax.random.PRNGKey(2), EPISODES)
    returns = jax.jit(jax.vmap(episode))(keys)
    assert_within_4_se(returns, joint_value(model, JointPolicy.from_observation_tables(model, tables), 1.0))


@pytest.mark.parametrize("env,message", [
    ({"name": "dpomdp", "horizon": 3}, "env.problem: required"),
    ({"name": "dpomdp", "problem": "dectiger"}, "env.horizon: must be >= 1"),
    ({"name": "dpomdp", "problem": "dectiger", "horizon": -2}, "env.horizon: must be >= 1"),
    ({"name": "dpomdp", "problem": "dectiger", "horizon": 2.5}, "env.horizon: expected an integer"),
    ({"name": "dpomdp", "problem": "tigers", "horizon": 3}, "env.problem: 'tigers' is neither a file nor a shipped"),
    ({"name": "dpomdp", "problem": "dectiger", "horizon": 3, "state_time": "yes"}, "env.state_time: expected true"),
])
def test_config_errors_name_the_field(env, message):
    with pytest.raises(C.ConfigError) as err:
        make_env(C.from_dict({"env": env}).env)
    assert message in str(err.value)


def test_unreadable_problem_file_names_the_field(tmp_path):
    bad = tmp_path / "bad.dpomdp"
    bad.write_text("agents: 2\ndiscount: 1\nvalues: reward\nstates: 2\nstart: 0.3 0.3\n")
    with pytest.raises(C.ConfigError, match=r"env.problem: cannot read .*bad.dpomdp"):
        make_env(C.from_dict({"env": {"name": "dpomdp", "problem": str(bad), "horizon": 2}}).env)
