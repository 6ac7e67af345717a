"""Small real configs and batches shared by the core tests."""
import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core import config as C
from decadqn_core.envs import make_env
from decadqn_core.update import build

CLIMB = [[11, -30, 0], [-30, 7, 6], [0, 0, 5]]


def matrix_cfg(algo="dec_adqn", **train):
    t = {"total_timesteps": 20000, "num_envs": 4, "num_steps": 4, "buffer_size": 64, "batch_size": 8,
         "learning_starts": 0, "lr": 1e-2, "lr_linear_decay": False, "num_epochs": 1,
         "target_update_interval": 3, "test_interval": 0}
    t.update(train)
    return C.from_dict({"env": {"name": "matrix_game", "payoff": CLIMB, "rew_shaping_horizon": 0},
                        "network": {"hidden": 8}, "algo": {"name": algo}, "train": t})


def learner_for(cfg):
    spec = make_env(cfg.env).spec
    return build(cfg, spec), spec


def random_batch(spec, B, T, key, critic_hidden, hidden, first_every=None):
    """A batch of the sequence contract with random contents (vector observations). Drawn with
    numpy from the key's bits: eager jax.random draws compile a program (about 1 s) for each
    new shape."""
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
                                           else key))
    N, A = spec.num_agents, spec.num_actions
    first = np.zeros((B, T), bool)
    if first_every:
        first[:, ::first_every] = True
    term = np.roll(first, -1, axis=1)
    term[:, -1] = False
    return {
        "obs": jnp.asarray(rng.standard_normal((B, T, N, *spec.obs_shape)), jnp.float32),
        "state": jnp.asarray(rng.standard_normal((B, T, *spec.state_shape)), jnp.float32),
        "action": jnp.asarray(rng.integers(0, A, (B, T, N)), jnp.int32),
        "avail": jnp.ones((B, T, N, A), bool),
        "reward": jnp.asarray(rng.standard_normal((B, T)), jnp.float32),
        "terminated": jnp.asarray(term), "truncated": jnp.zeros((B, T), bool),
        "first": jnp.asarray(first), "valid": jnp.ones((B, T), bool),
        "h0_agents": jnp.zeros((B, N, hidden)), "h0_critic": jnp.zeros((B, critic_hidden)),
        "param_version": jnp.zeros((B,), jnp.int32),
    }
