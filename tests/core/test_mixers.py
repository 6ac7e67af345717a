"""Structural properties of the baselines' mixers, checked by enumeration."""
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from decadqn_core.networks.mixers import QMixMixer, QPlexMixer


def test_qmix_is_monotonic_in_every_utility():
    mixer = QMixMixer(3, 8, 16, init_scale=1.0)
    q = jax.random.normal(jax.random.PRNGKey(0), (64, 3))
    s = jax.random.normal(jax.random.PRNGKey(1), (64, 5))
    params = mixer.init(jax.random.PRNGKey(2), q, s)
    grads = jax.vmap(jax.grad(lambda qq, ss: mixer.apply(params, qq[None], ss[None])[0]))(q, s)
    assert np.all(np.asarray(grads) >= 0.0)
    assert np.any(np.asarray(grads) > 1e-4)


def test_qplex_joint_greedy_is_the_individual_greedy():
    n, a = 2, 3
    mixer = QPlexMixer(n, a, heads=2, embed_dim=8)
    key = jax.random.PRNGKey(0)
    s = jax.random.normal(key, (1, 4))
    params = mixer.init(key, jnp.zeros((1, n)), jnp.zeros((1, n)), s, jnp.zeros((1, n), jnp.int32))
    joint = np.array(list(itertools.product(range(a), repeat=n)))
    for trial in range(20):
        q = jax.random.normal(jax.random.PRNGKey(trial + 1), (n, a)) * 3
        v = jnp.max(q, -1)
        q_sel = q[jnp.arange(n)[None, :], joint]  # [J, N]
        tot = mixer.apply(params, q_sel, jnp.broadcast_to(v, q_sel.shape), jnp.repeat(s, len(joint), 0),
                          jnp.asarray(joint))
        best = joint[int(jnp.argmax(tot))]
        np.testing.assert_array_equal(best, np.asarray(jnp.argmax(q, -1)))
