from envtest_utils import check_episode_boundaries, check_timestep, rollout
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decadqn_core.config import OVERCOOKED_V1_LAYOUTS, ConfigError, EnvConfig
from decadqn_core.envs import make_env

GRID = {
    "cramped_room": (4, 5),
    "asymm_advantages": (5, 9),
    "coord_ring": (5, 5),
    "forced_coord": (5, 5),
    "counter_circuit": (5, 8),
}

U, D, R, L, S, I = 0, 1, 2, 3, 4, 5  # jaxmarl v1 action order differs from v2's
# cramped_room: agent 0 starts at (x=1, y=1) next to an onion pile on its left; pot (2, 0),
# plate pile (1, 3), serving spot (3, 3). Agent 1 stays put.
SOUP_SCRIPT = [L, I, R, U, I] * 3 + [D, L, D, I] + [S] * 14 + [R, U, I] + [D, R, D, I]


def _cfg(**kw):
    return EnvConfig(name="overcooked", **kw)


@pytest.mark.parametrize("layout", OVERCOOKED_V1_LAYOUTS)
def test_spec_dims_per_layout(layout):
    env = make_env(_cfg(layout=layout))
    s = env.spec
    assert (s.num_agents, s.num_actions, s.max_steps) == (2, 6, 400)
    assert s.obs_shape == s.state_shape == (*GRID[layout], 26)
    assert s.obs_dtype == np.uint8 and s.state_dtype == np.uint8
    assert s.obs_kind == "image" and s.state_kind == "image"
    _, ts = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    check_timestep(env, ts)


def test_vmap_jit_truncates_at_max_steps_and_resets():
    env = make_env(_cfg(layout="forced_coord", max_steps=5))
    ts0, traj = rollout(env, jax.random.PRNGKey(0), num_envs=4, num_steps=11)
    check_timestep(env, ts0, (4,))
    check_timestep(env, traj, (11, 4))
    check_episode_boundaries(traj)
    ends = np.zeros((11, 4), dtype=bool)
    ends[[4, 9]] = True
    np.testing.assert_array_equal(np.asarray(traj.truncated), ends)
    assert not np.asarray(traj.terminated).any()
    # After a reset the grid is the initial one again; jaxmarl v1 redraws only the agents'
    # orientations (channels 2-9) at each reset.
    keep = [c for c in range(26) if not 2 <= c <= 9]
    np.testing.assert_array_equal(np.asarray(traj.obs[4])[..., keep], np.asarray(ts0.obs)[..., keep])
    # The global state is agent 0's (complete) view.
    np.testing.assert_array_equal(np.asarray(traj.state), np.asarray(traj.obs[:, :, 0]))
    assert np.asarray(traj.avail).all()


def test_scripted_soup_delivery_is_plus_20_once_with_shaping():
    env = make_env(_cfg(layout="cramped_room", max_steps=len(SOUP_SCRIPT) + 5))
    actions = jnp.array([[a, S] for a in SOUP_SCRIPT], dtype=jnp.int32)

    @jax.jit
    def run(key):
        st, _ = env.reset(key)

        def body(st, xs):
            k, a = xs
            return env.step(k, st, a)

        return jax.lax.scan(body, st, (jax.random.split(key, len(SOUP_SCRIPT)), actions))[1]

    traj = run(jax.random.PRNGKey(0))
    reward, shaped = np.asarray(traj.reward), np.asarray(traj.shaped_reward)
    assert reward[-1] == 20.0 and reward.sum() == 20.0
    np.testing.assert_array_equal(np.sort(shaped[shaped != 0]), [3.0, 3.0, 3.0, 3.0, 5.0])
    assert not np.asarray(traj.first).any()


def test_unknown_layout_names_valid_choices():
    with pytest.raises(ConfigError, match="counter_circuit") as err:
        make_env(_cfg(layout="cramped_room_v2"))
    assert "env.layout" in str(err.value)
