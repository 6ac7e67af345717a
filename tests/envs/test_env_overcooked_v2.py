from envtest_utils import check_episode_boundaries, check_timestep, rollout
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decadqn_core.config import OVERCOOKED_V2_LAYOUTS, ConfigError, EnvConfig
from decadqn_core.envs import make_env
from decadqn_core.envs._jaxmarl_common import make_jaxmarl

# H, W of the classic layouts (docs/reference.md, "jaxmarl 0.2.0").
GRID = {
    "cramped_room": (4, 5),
    "asymm_advantages": (5, 9),
    "coord_ring": (5, 5),
    "forced_coord": (5, 5),
    "counter_circuit": (5, 8),
}

R, D, L, U, S, I = 0, 1, 2, 3, 4, 5
# cramped_room, agent 0 starts at (x=3, y=1) next to an onion pile on its right; the pot is at
# (2, 0), the plate pile at (1, 3), the serving spot at (3, 3). Agent 1 stays put.
SOUP_SCRIPT = (
    [R, I, L, U, I] * 3  # three onions into the pot: 3 x shaped +3, the pot starts cooking
    + [D, L, D, I]  # fetch a plate: shaped +3
    + [S] * 14  # wait for the soup
    + [R, U, I]  # plate the soup: shaped +5
    + [D, R, D, I]  # serve: +20
)


def _cfg(**kw):
    return EnvConfig(name="overcooked_v2", **kw)


@pytest.mark.parametrize("layout", OVERCOOKED_V2_LAYOUTS)
def test_spec_dims_per_layout(layout):
    env = make_env(_cfg(layout=layout))
    s = env.spec
    assert (s.num_agents, s.num_actions, s.max_steps) == (2, 6, 400)
    assert s.obs_shape == (5, 5, 30) and s.state_shape == (*GRID[layout], 30)
    assert s.obs_dtype == np.uint8 and s.state_dtype == np.uint8
    assert s.obs_kind == "image" and s.state_kind == "image"
    _, ts = jax.jit(env.reset)(jax.random.PRNGKey(0))
    check_timestep(env, ts)
    assert bool(ts.first) and np.asarray(ts.avail).all()


def test_vmap_jit_truncates_at_max_steps_and_resets():
    env = make_env(_cfg(layout="coord_ring", max_steps=5))
    ts0, traj = rollout(env, jax.random.PRNGKey(0), num_envs=4, num_steps=12)
    check_timestep(env, ts0, (4,))
    check_timestep(env, traj, (12, 4))
    check_episode_boundaries(traj)
    ends = np.zeros((12, 4), dtype=bool)
    ends[[4, 9]] = True  # steps 5 and 10 end an episode of max_steps=5
    np.testing.assert_array_equal(np.asarray(traj.truncated), ends)
    assert not np.asarray(traj.terminated).any()
    # After a reset the observation is the initial one again (fixed start positions).
    np.testing.assert_array_equal(np.asarray(traj.obs[4]), np.asarray(ts0.obs))
    np.testing.assert_array_equal(np.asarray(traj.state[9]), np.asarray(ts0.state))
    assert not np.array_equal(np.asarray(traj.obs[3]), np.asarray(ts0.obs))


def test_global_state_is_agent0_full_view():
    raw = make_jaxmarl("overcooked_v2", layout="asymm_advantages", agent_view_size=2)
    env = make_env(_cfg(layout="asymm_advantages"))
    st, ts = jax.jit(env.reset)(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(np.asarray(ts.state), np.asarray(raw.get_obs_default(st)[0]))


def test_scripted_soup_delivery_is_plus_20_once_with_shaping():
    env = make_env(_cfg(layout="cramped_room", max_steps=len(SOUP_SCRIPT) + 5))
    raw = make_jaxmarl("overcooked_v2", layout="cramped_room", agent_view_size=2)
    actions = jnp.array([[a, S] for a in SOUP_SCRIPT], dtype=jnp.int32)

    @jax.jit
    def run(key):
        st, _ = env.reset(key)
        keys = jax.random.split(key, len(SOUP_SCRIPT))

        def body(st, xs):
            k, a = xs
            return env.step(k, st, a)

        st_before_last, traj = jax.lax.scan(body, st, (keys[:-1], actions[:-1]))
        _, last = env.step(keys[-1], st_before_last, actions[-1])
        # The same last step on raw jaxmarl: what does each agent get for the delivery?
        raw_actions = {"agent_0": actions[-1, 0], "agent_1": actions[-1, 1]}
        _, _, raw_rewards, _, _ = raw.step_env(keys[-1], st_before_last, raw_actions)
        traj = jax.tree.map(lambda xs, x: jnp.concatenate([xs, x[None]]), traj, last)
        return traj, raw_rewards

    traj, raw_rewards = run(jax.random.PRNGKey(0))
    reward, shaped = np.asarray(traj.reward), np.asarray(traj.shaped_reward)
    assert reward[-1] == 20.0 and reward.sum() == 20.0  # one soup, counted once for the team
    np.testing.assert_array_equal(np.sort(shaped[shaped != 0]), [3.0, 3.0, 3.0, 3.0, 5.0])
    assert not np.asarray(traj.first).any()
    # jaxmarl hands the same, already team-summed reward to every agent.
    assert float(raw_rewards["agent_0"]) == float(raw_rewards["agent_1"]) == 20.0


def test_observations_fit_uint8():
    raw = make_jaxmarl("overcooked_v2", layout="counter_circuit", agent_view_size=2)

    @jax.jit
    def run(key):
        obs, st = raw.reset(key)

        def body(st, k):
            k1, k2 = jax.random.split(k)
            acts = {a: jax.random.randint(k1, (), 0, 6) for a in raw.agents}
            obs, st, _, _, _ = raw.step_env(k2, st, acts)
            full = raw.get_obs_default(st)
            return st, (jnp.stack([obs[a] for a in raw.agents]), full)

        return jax.lax.scan(body, st, jax.random.split(key, 50))[1]

    obs, full = run(jax.random.PRNGKey(0))
    for x in (obs, full):
        assert int(x.min()) >= 0 and int(x.max()) <= 255


def test_full_grid_when_view_size_zero():
    env = make_env(_cfg(layout="forced_coord", agent_view_size=0))
    assert env.spec.obs_shape == (5, 5, 30)
    env = make_env(_cfg(layout="counter_circuit", agent_view_size=0))
    assert env.spec.obs_shape == (5, 8, 30)


def test_unknown_layout_names_valid_choices():
    with pytest.raises(ConfigError, match="cramped_room") as err:
        make_env(_cfg(layout="kitchen"))
    assert "env.layout" in str(err.value)
