from envtest_utils import check_episode_boundaries, check_timestep, random_available_actions, rollout
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decadqn_core.config import SMAX_MAPS, ConfigError, EnvConfig
from decadqn_core.envs import make_env

# obs / state / actions per ally (docs/reference.md, "jaxmarl 0.2.0"), and the number of allies.
DIMS = {
    "3m": (75, 72, 8, 3),
    "2s3z": (127, 120, 10, 5),
    "3s5z": (205, 192, 13, 8),
    "5m_vs_6m": (140, 132, 11, 5),
    "10m_vs_11m": (270, 252, 16, 10),
    "3s5z_vs_3s6z": (218, 204, 14, 8),
    "3s_vs_5z": (101, 96, 10, 3),
    "6h_vs_8z": (179, 168, 13, 6),
    "smacv2_5_units": (127, 120, 10, 5),
    "smacv2_10_units": (257, 240, 15, 10),
}


def _cfg(**kw):
    return EnvConfig(name="smax", **kw)


def test_dims_table_covers_every_map():
    assert set(DIMS) == set(SMAX_MAPS)


@pytest.mark.parametrize("map_name", SMAX_MAPS)
def test_spec_dims_per_map(map_name):
    env = make_env(_cfg(map=map_name))
    s = env.spec
    obs_dim, state_dim, n_actions, n_allies = DIMS[map_name]
    assert (s.num_agents, s.obs_shape, s.state_shape, s.num_actions) == (n_allies, (obs_dim,), (state_dim,), n_actions)
    assert s.obs_dtype == np.float32 and s.state_dtype == np.float32 and s.max_steps == 100
    assert s.obs_kind == "vector" and s.state_kind == "vector"
    # Tracing reset checks the shapes it really returns without paying for a compile per map.
    _, ts = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    check_timestep(env, ts)


def _episode_lengths(first: np.ndarray) -> np.ndarray:
    """Length so far of the episode each step belongs to (1 on its first transition)."""
    length = np.zeros(first.shape, dtype=int)
    run = np.zeros(first.shape[1], dtype=int)
    for t in range(first.shape[0]):
        run = run + 1
        length[t] = run
        run = np.where(first[t], 0, run)
    return length


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_random_available_rollout_terminates_or_truncates_at_max_steps():
    # With a 20-step limit random play on 3m sometimes decides the battle and sometimes not.
    env = make_env(_cfg(map="3m", max_steps=20))
    assert env.spec.max_steps == 20
    ts0, traj = rollout(env, jax.random.PRNGKey(0), num_envs=4, num_steps=60)
    check_timestep(env, ts0, (4,))
    check_timestep(env, traj, (60, 4))
    check_episode_boundaries(traj)
    avail = np.asarray(traj.avail)
    assert avail.any(axis=-1).all() and np.asarray(ts0.avail).any(axis=-1).all()
    term, trunc, won = (np.asarray(x) for x in (traj.terminated, traj.truncated, traj.won))
    length = _episode_lengths(np.asarray(traj.first))
    assert length.max() <= 20
    np.testing.assert_array_equal(trunc, (length == 20) & ~term)  # exactly max_steps transitions
    assert term.any() and trunc.any()
    assert not (won & ~term).any()
    assert np.abs(np.asarray(traj.reward)).sum() > 0


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_avail_is_that_of_the_state_the_env_goes_on_from_after_a_reset_too():
    """Each step's avail is jaxmarl's get_avail_actions of the state it returns, on the steps
    that ended an episode (the reset's state) as on the others: computed once a step, from
    the state kept, it must not be the finished episode's."""
    from jaxmarl.environments.smax import HeuristicEnemySMAX, map_name_to_scenario

    env = make_env(_cfg(map="3m", max_steps=20))
    ref = HeuristicEnemySMAX(scenario=map_name_to_scenario("3m"))
    n = 4

    def own(st):
        avail = ref.get_avail_actions(st)
        return jnp.stack([avail[a] for a in ref.agents]).astype(bool)

    @jax.jit
    def run(key):
        k_reset, k_run = jax.random.split(key)
        st, ts = jax.vmap(env.reset)(jax.random.split(k_reset, n))

        def body(carry, k):
            st, ts = carry
            k_act, k_step = jax.random.split(k)
            st, ts = jax.vmap(env.step)(jax.random.split(k_step, n), st, random_available_actions(k_act, ts.avail))
            return (st, ts), (ts.avail, jax.vmap(own)(st), ts.first)

        return jax.lax.scan(body, (st, ts), jax.random.split(k_run, 60))[1]

    avail, expected, first = (np.asarray(x) for x in run(jax.random.PRNGKey(3)))
    assert first.sum() >= 4, "too few episodes ended to check the steps after a reset"
    np.testing.assert_array_equal(avail[first], expected[first])
    np.testing.assert_array_equal(avail, expected)


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_decided_battles_terminate_with_win_flag_and_scaled_reward():
    """From one start: nothing changed / enemies wiped / allies wiped / both wiped, one step each."""
    from jaxmarl.environments.smax import HeuristicEnemySMAX, map_name_to_scenario

    env = make_env(_cfg(map="3m", reward_scale=10.0))
    raw = HeuristicEnemySMAX(scenario=map_name_to_scenario("3m"))
    n = env.spec.num_agents
    st, ts = env.reset(jax.random.PRNGKey(0))
    h = st.state.unit_health
    healths = jnp.stack([h, h.at[n:].set(0.0), h.at[:n].set(0.0), jnp.zeros_like(h)])
    states = jax.vmap(lambda hh: st.replace(state=st.state.replace(unit_health=hh)))(healths)
    actions = jnp.full((4, n), 4, dtype=jnp.int32)  # everyone stops
    keys = jax.random.split(jax.random.PRNGKey(2), 4)

    @jax.jit
    def both(keys, states, actions):
        nxt, ts = jax.vmap(env.step)(keys, states, actions)
        # The step raw jaxmarl takes from the same state with the same key.
        k_step = jax.vmap(lambda k: jax.random.split(k)[0])(keys)
        acts = {a: actions[:, i] for i, a in enumerate(raw.agents)}
        _, _, raw_rewards, _, _ = jax.vmap(raw.step_env)(k_step, states, acts)
        return nxt, ts, raw_rewards[raw.agents[0]]

    nxt, ts2, raw_reward = both(keys, states, actions)
    np.testing.assert_array_equal(np.asarray(ts2.terminated), [False, True, True, True])
    np.testing.assert_array_equal(np.asarray(ts2.won), [False, True, False, False])  # a mutual wipe is a draw
    assert not np.asarray(ts2.truncated).any()
    np.testing.assert_array_equal(np.asarray(ts2.first), np.asarray(ts2.terminated))
    np.testing.assert_allclose(np.asarray(ts2.reward), 10.0 * np.asarray(raw_reward), rtol=1e-6)
    assert float(ts2.reward[1]) == pytest.approx(10.0)  # the +1 win bonus, scaled
    # Decided battles restart: the returned states are fresh battles.
    alive, steps = np.asarray(nxt.state.unit_alive), np.asarray(nxt.state.step)
    assert alive[1:].all() and (steps[1:] == 0).all() and steps[0] == 1


def _two_resets(**kw):
    env = make_env(_cfg(map="smacv2_5_units", **kw))
    reset = jax.jit(env.reset)
    (a, _), (b, _) = reset(jax.random.PRNGKey(1)), reset(jax.random.PRNGKey(2))
    same_types = np.array_equal(np.asarray(a.state.unit_types), np.asarray(b.state.unit_types))
    same_pos = np.array_equal(np.asarray(a.state.unit_positions), np.asarray(b.state.unit_positions))
    return same_types, same_pos


@pytest.mark.parametrize(
    "kw,expect",
    [
        ({}, (False, False)),
        ({"fix_unit_types": True}, (True, False)),
        ({"fix_start_positions": True}, (False, True)),
    ],
)
def test_smacv2_ablations_fix_what_they_say(kw, expect):
    assert _two_resets(**kw) == expect


def test_smacv2_10_units_both_fixed_keeps_dims():
    env = make_env(_cfg(map="smacv2_10_units", fix_unit_types=True, fix_start_positions=True))
    _, ts = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    check_timestep(env, ts)
    assert env.spec.obs_shape == (257,) and env.spec.state_shape == (240,)


def test_unknown_map_names_valid_choices():
    with pytest.raises(ConfigError, match="2s3z") as err:
        make_env(_cfg(map="4m"))
    assert "env.map" in str(err.value)


def test_ablation_on_unrandomised_map_is_rejected():
    with pytest.raises(ConfigError, match="smacv2_5_units"):
        make_env(_cfg(map="3m", fix_unit_types=True))
