"""The history U sees: episode-aligned rollouts (every stored sequence starts an episode) and
burn-in (steps that rebuild the recurrent states and carry no loss)."""
from helpers import learner_for, matrix_cfg, random_batch
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core.algos import common as AC
from decadqn_core.algos import dec_adqn
from decadqn_core.fused import FusedTrainer
from decadqn_core.presets import CONFIG_DIR
from decadqn_core.update import critic_hidden_size

# SMAX 3m with 7-step episodes and 10-step rollouts: continuing rollouts would start most
# sequences in the middle of an episode.
SMALL = ["network.hidden=8", "train.num_envs=3", "train.num_steps=10", "train.batch_size=2",
         "train.buffer_size=64", "train.learning_starts=0", "train.test_interval=0", "env.max_steps=7"]


def stored_sequences(trainer: FusedTrainer, rollouts: int) -> dict:
    state = trainer.init()
    collect = jax.jit(trainer._collect)
    for _ in range(rollouts):
        state, _, _ = collect(state)
    n = int(state.buffer.size)
    return {k: np.asarray(v[:n]) for k, v in state.buffer.data.items()}


def test_smax_presets_are_episode_aligned():
    assert C.load(CONFIG_DIR / "paper" / "smax_2s3z.yaml").train.reset_every_rollout
    assert not C.load(CONFIG_DIR / "paper" / "overcooked_v2_cramped_room.yaml").train.reset_every_rollout


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_episode_aligned_sequences_start_at_an_episodes_first_step():
    cfg = C.load(CONFIG_DIR / "smoke" / "smax_3m.yaml", SMALL)
    trainer = FusedTrainer(cfg)
    seqs = stored_sequences(trainer, 4)
    assert seqs["valid"].shape == (12, 10)  # T = num_steps: nothing carried from the last rollout
    assert seqs["valid"].all()
    assert seqs["first"][:, 0].all()
    np.testing.assert_array_equal(seqs["h0_agents"], 0.0)
    # Episodes inside a sequence still start right after the previous one ended.
    done = seqs["terminated"] | seqs["truncated"]
    np.testing.assert_array_equal(seqs["first"][:, 1:], done[:, :-1])

    control = stored_sequences(FusedTrainer(C.replace(cfg, train={"reset_every_rollout": False})), 4)
    assert not control["first"][:, 0].all(), "continuing rollouts were expected to start mid-episode"


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_the_actor_cuts_the_same_episode_aligned_sequences():
    from services.roles.actor import ActorLoop  # the distributed path: its own jitted act function

    cfg = C.load(CONFIG_DIR / "smoke" / "smax_3m.yaml", SMALL)
    actor = ActorLoop(cfg, 0, replay_resolve=lambda: "127.0.0.1:1", params_resolve=lambda: "127.0.0.1:1", token=None)
    act, carry, tail, key = actor._build()
    params = FusedTrainer(cfg).init().train.params["agent"]
    for i in range(3):
        key, k = jax.random.split(key)
        carry, tail, seqs, _, _ = act(params, carry, tail, i * 30, k, i)
        seqs = jax.device_get(seqs)
        assert seqs["first"].shape == (3, 10) and seqs["first"][:, 0].all()
        np.testing.assert_array_equal(seqs["h0_agents"], 0.0)
    assert actor.table_spec.fields[0].shape[0] == 10


def test_burn_in_is_refused_with_episode_aligned_rollouts():
    with pytest.raises(C.ConfigError, match="train.burn_in: must be 0 with train.reset_every_rollout"):
        C.load(CONFIG_DIR / "smoke" / "smax_3m.yaml", ["train.burn_in=4"])


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_u_burn_in_steps_carry_no_loss():
    b, T, B = 3, 9, 4
    cfg = matrix_cfg(burn_in=b, num_steps=T - b - 1)
    learner, spec = learner_for(cfg)
    state = learner.init(jax.random.PRNGKey(0))
    batch = random_batch(spec, B, T, jax.random.PRNGKey(1), critic_hidden_size(learner), 8)
    model = learner.model
    loss = jax.jit(lambda p, bt: dec_adqn.loss(model, p, state.target, AC.time_major(bt)))
    base, metrics = loss(state.params, batch)
    # Every transition after burn-in has a target, none before.
    assert float(metrics["td_steps"]) == (T - b - 1) * B
    # Rewards and terminations of the burn-in steps do not enter the loss.
    changed = dict(batch, reward=batch["reward"].at[:, :b].add(100.0),
                   terminated=batch["terminated"].at[:, :b].set(True))
    np.testing.assert_allclose(float(loss(state.params, changed)[0]), float(base), rtol=1e-6)
    later = dict(batch, reward=batch["reward"].at[:, b].add(100.0))
    assert abs(float(loss(state.params, later)[0]) - float(base)) > 1.0
    # No gradient reaches the burn-in inputs, of U or of the agents; the steps after do.
    g = jax.grad(lambda o, s: loss(state.params, dict(batch, obs=o, state=s))[0], argnums=(0, 1))(
        batch["obs"], batch["state"])
    for x in g:
        x = np.asarray(x)
        assert np.all(x[:, :b] == 0.0) and np.any(x[:, b:] != 0.0)
    # Burn-in warms U: its values equal a run over the whole sequence from h0, cut after b.
    tm = AC.time_major(batch)
    u, _ = dec_adqn.critic_values(model, state.params["critic"], tm, tm["action"][b:])
    _, u_full, _ = model.critic.apply(state.params["critic"], tm["h0_critic"], tm["obs"], tm["state"],
                                      tm["action"], tm["action"], tm["first"])
    np.testing.assert_allclose(np.asarray(u), np.asarray(u_full[b:]), atol=1e-5)
    assert jnp.all(jnp.isfinite(u))
