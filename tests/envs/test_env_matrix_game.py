from envtest_utils import check_episode_boundaries, check_timestep, rollout
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decadqn_core.config import ConfigError, EnvConfig
from decadqn_core.envs import make_env

CLIMB = ((11.0, -30.0, 0.0), (-30.0, 7.0, 6.0), (0.0, 0.0, 5.0))


def test_spec_and_reset():
    env = make_env(EnvConfig(name="matrix_game", payoff=CLIMB))
    s = env.spec
    assert (s.num_agents, s.num_actions, s.obs_shape, s.state_shape, s.max_steps) == (2, 3, (2,), (1,), 1)
    assert s.obs_kind == "vector" and s.state_kind == "vector"
    _, ts = jax.jit(env.reset)(jax.random.PRNGKey(0))
    check_timestep(env, ts)
    assert bool(ts.first) and float(ts.reward) == 0.0
    assert np.asarray(ts.avail).all()
    # Agent ids are the only thing that tells the agents apart.
    np.testing.assert_array_equal(np.asarray(ts.obs), np.eye(2))


def test_every_joint_action_gets_its_payoff_and_ends_the_episode():
    env = make_env(EnvConfig(name="matrix_game", payoff=CLIMB))
    u0, u1 = jnp.meshgrid(jnp.arange(3), jnp.arange(3), indexing="ij")
    actions = jnp.stack([u0.ravel(), u1.ravel()], axis=-1).astype(jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(1), 9)
    states, _ = jax.vmap(env.reset)(keys)
    _, ts = jax.jit(jax.vmap(env.step))(keys, states, actions)
    check_timestep(env, ts, (9,))
    np.testing.assert_allclose(np.asarray(ts.reward), np.asarray(CLIMB).ravel())
    assert np.asarray(ts.terminated).all() and not np.asarray(ts.truncated).any()
    assert np.asarray(ts.first).all()


def test_vmap_jit_rollout_boundaries():
    env = make_env(EnvConfig(name="matrix_game", payoff=CLIMB))
    ts0, traj = rollout(env, jax.random.PRNGKey(2), num_envs=4, num_steps=5)
    check_timestep(env, ts0, (4,))
    check_timestep(env, traj, (5, 4))
    check_episode_boundaries(traj)
    assert np.asarray(traj.terminated).all()


def test_rectangular_table_masks_surplus_actions():
    payoff = ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0))  # agent 0 has 2 actions, agent 1 has 3
    env = make_env(EnvConfig(name="matrix_game", payoff=payoff))
    assert env.spec.num_actions == 3
    state, ts = env.reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(ts.avail), [[True, True, False], [True, True, True]])
    _, ts = env.step(jax.random.PRNGKey(0), state, jnp.array([1, 2], dtype=jnp.int32))
    assert float(ts.reward) == 6.0
    np.testing.assert_array_equal(np.asarray(ts.avail), [[True, True, False], [True, True, True]])


@pytest.mark.parametrize("payoff", [(), ((1.0, 2.0), (3.0,)), ((),)])
def test_bad_payoff_is_a_config_error(payoff):
    with pytest.raises(ConfigError, match="env.payoff"):
        make_env(EnvConfig(name="matrix_game", payoff=payoff))
