"""Structural properties of the baselines' mixers, checked by enumeration."""
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from decadqn_core.networks.mixers import QMixMixer, QPlexMixer


def test_qmix_is_monotonic_in_every_utility():
    mixer = QMixMixer(3, 8, 16, init_scale=1.0)
    q = jax.random.normal(jax.random.PRNGKey(0), (64, 3))
    s = jax.random.normal(jax.random.PRNGKey(1), (64, 5))
    params = jax.jit(mixer.init)(jax.random.PRNGKey(2), q, s)
    grads = jax.jit(jax.vmap(jax.grad(lambda qq, ss: mixer.apply(params, qq[None], ss[None])[0])))(q, s)
    assert np.all(np.asarray(grads) >= 0.0)
    assert np.any(np.asarray(grads) > 1e-4)


@pytest.mark.slow  # a training program or long wait: make test, not make check
def test_qplex_joint_greedy_is_the_individual_greedy():
    n, a = 2, 3
    mixer = QPlexMixer(n, a, num_kernel=2, adv_hypernet_layers=3, adv_hypernet_embed=8, hypernet_embed=8)
    key = jax.random.PRNGKey(0)
    s = jax.random.normal(key, (1, 4))
    params = jax.jit(mixer.init)(key, jnp.zeros((1, n)), jnp.zeros((1, n)), s, jnp.zeros((1, n), jnp.int32))
    joint = np.array(list(itertools.product(range(a), repeat=n)))
    for trial in range(20):
        q = jax.random.normal(jax.random.PRNGKey(trial + 1), (n, a)) * 3
        v = jnp.max(q, -1)
        q_sel = q[jnp.arange(n)[None, :], joint]  # [J, N]
        tot = mixer.apply(params, q_sel, jnp.broadcast_to(v, q_sel.shape), jnp.repeat(s, len(joint), 0),
                          jnp.asarray(joint))
        best = joint[int(jnp.argmax(tot))]
        np.testing.assert_array_equal(best, np.asarray(jnp.argmax(q, -1)))


def _qplex(n=3, a=4, state_dim=6):
    mixer = QPlexMixer(n, a, num_kernel=3, adv_hypernet_layers=3, adv_hypernet_embed=16, hypernet_embed=16)
    k = jax.random.split(jax.random.PRNGKey(7), 5)
    s = jax.random.normal(k[0], (32, state_dim))
    q_all = jax.random.normal(k[1], (32, n, a)) * 2
    action = jax.random.randint(k[2], (32, n), 0, a)
    q = jnp.take_along_axis(q_all, action[..., None], -1)[..., 0]
    v = jnp.max(q_all, -1)
    params = jax.jit(mixer.init)(k[3], q, v, s, action)
    return mixer, params, q, v, s, action


def test_qplex_value_is_its_duplex_dueling_decomposition():
    mixer, params, q, v, s, action = _qplex()
    w, b = mixer.apply(params, s, 1, method=QPlexMixer.transform)
    lam = mixer.apply(params, s, action, method=QPlexMixer.weights)
    assert np.all(np.asarray(w) > 0) and np.all(np.asarray(lam) > 0)
    q_t, v_t = w * q + b, w * v + b
    expected = jnp.sum(v_t, -1) + jnp.sum(lam * (q_t - v_t), -1)  # sum V' + sum lambda A'
    np.testing.assert_allclose(mixer.apply(params, q, v, s, action), expected, rtol=1e-5, atol=1e-5)
    # Some advantages are strictly negative, so lambda really enters the value.
    assert np.any(np.asarray(q - v) < -1e-3)


def test_qplex_advantage_path_carries_no_gradient_into_the_utilities():
    mixer, params, q, v, s, action = _qplex()
    total = lambda qq, vv: jnp.sum(mixer.apply(params, qq, vv, s, action))
    dq, dv = jax.jit(jax.grad(total, argnums=(0, 1)))(q, v)
    w, _ = mixer.apply(params, s, 1, method=QPlexMixer.transform)
    # Through sum_i Q_i' only: dQ_tot/dQ_i = w_i, whatever lambda is; V_i only enters the
    # stopped advantage.
    np.testing.assert_allclose(dq, w, rtol=1e-4)  # float32 rounding; a leak through the advantage is O(1)
    np.testing.assert_array_equal(np.asarray(dv), 0.0)
    # The attention weights themselves do learn from the advantage.
    g = jax.jit(jax.grad(lambda p: jnp.sum(mixer.apply(p, q, v, s, action))))(params)
    si = jax.tree_util.tree_leaves(g["params"]["si_weight"])
    assert any(float(jnp.max(jnp.abs(x))) > 0 for x in si)


def test_qmix_hypernetworks_start_as_jaxmarl_orthogonal_at_the_init_scale():
    mixer = QMixMixer(3, 8, 16, init_scale=0.001)
    params = jax.jit(mixer.init)(jax.random.PRNGKey(0), jnp.zeros((1, 3)), jnp.zeros((1, 5)))["params"]
    for name in ("hyper_w1_0", "hyper_w1_1", "hyper_w2_0", "hyper_w2_1", "hyper_b1", "hyper_b2_0", "hyper_b2_1"):
        k = np.asarray(params[name]["kernel"])
        gram = k.T @ k if k.shape[0] >= k.shape[1] else k @ k.T
        np.testing.assert_allclose(gram, 1e-6 * np.eye(len(gram)), atol=1e-9, err_msg=name)
        np.testing.assert_array_equal(np.asarray(params[name]["bias"]), 0.0)


def test_qplex_layers_start_as_torch_linear_defaults():
    # The reference (pymarl dmaq_general / DMAQ_SI_Weight) keeps nn.Linear's default init:
    # kernel and bias U(-1/sqrt(fan_in), 1/sqrt(fan_in)). flax's Dense default (lecun_normal
    # kernel, zero bias) made SMAX 3m's initial QPLEX loss ~260x larger (docs/algorithms.md).
    mixer = QPlexMixer(3, 5, num_kernel=2, adv_hypernet_layers=3, adv_hypernet_embed=64, hypernet_embed=64)
    n = 3
    params = jax.jit(mixer.init)(jax.random.PRNGKey(0), jnp.zeros((1, n)), jnp.zeros((1, n)), jnp.zeros((1, 40)),
                        jnp.zeros((1, n), jnp.int32))["params"]
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    kernels = {jax.tree_util.keystr(p[:-1]): np.asarray(x) for p, x in flat if p[-1].key == "kernel"}
    # Weight head and V (2 layers each), and 3 extractors x 3 layers stacked over the 2 kernels.
    stacked = {p for p in kernels if "kernels" in p}
    assert len(kernels) == 2 * 2 + 3 * 3 and len(stacked) == 3 * 3
    assert all(kernels[p].shape[0] == 2 for p in stacked)
    for p in stacked:  # each kernel its own draw, not one copied
        assert not np.array_equal(kernels[p][0], kernels[p][1]), p
    for path, kernel in kernels.items():
        fan_in = kernel.shape[-2]
        bound = 1.0 / np.sqrt(fan_in)
        bias = np.asarray(dict((jax.tree_util.keystr(p[:-1]), x) for p, x in flat if p[-1].key == "bias")[path])
        for x in (kernel, bias):
            assert np.all(np.abs(x) <= bound), path
        assert np.any(bias != 0.0), path
        if kernel.size >= 1000:  # uniform on [-bound, bound]: variance bound^2 / 3
            np.testing.assert_allclose(kernel.var(), bound**2 / 3, rtol=0.15, err_msg=path)
