"""The project's orthogonal initializer (decadqn_core/networks/init.py): orthogonal, Haar, and no
LAPACK call in any program that initialises a run, so that no batched QR can wedge XLA's CPU
pool (the fused runs that hung: independent agents, vmapped seeds, QPLEX's kernels)."""
import flax.linen as nn
import jax
import numpy as np
import pytest

from decadqn_core import config as C
from decadqn_core.fused import FusedTrainer
from decadqn_core.networks.init import orthogonal
from decadqn_core.presets import CONFIG_DIR


@pytest.mark.parametrize("shape, axis", [((3, 5), -1), ((5, 3), -1), ((64, 64), -1), ((70, 40), -1),
                                          ((2, 3, 8), -1), ((8, 3, 2), 0), ((448, 448), -1)])
def test_orthogonal_has_orthonormal_rows_or_columns_like_flax(shape, axis):
    ref = np.asarray(nn.initializers.orthogonal(2.0, axis)(jax.random.PRNGKey(0), shape))
    for seed in range(6):  # one pass of Gram-Schmidt left some 64 x 64 draws orthogonal to 2e-4 only
        w = np.asarray(orthogonal(2.0, axis)(jax.random.PRNGKey(seed), shape), np.float64)
        assert w.shape == ref.shape == shape
        m = np.moveaxis(w, axis, -1).reshape(-1, shape[axis]) / 2.0
        np.testing.assert_allclose(np.linalg.svd(m, compute_uv=False), 1.0, atol=2e-6, err_msg=f"seed {seed}")


def test_orthogonal_is_haar_distributed():
    # For Q Haar on O(n), n >= 2: E[tr Q] = 0, E[(tr Q)^2] = 1, E[Q_00^2] = 1/n, P(det Q = 1) = 1/2.
    # Drawn vmapped, the batched case that used to be a batched LAPACK QR.
    n, samples = 4, 20000
    qs = np.asarray(jax.vmap(lambda k: orthogonal()(k, (n, n)))(jax.random.split(jax.random.PRNGKey(1), samples)))
    tr = np.trace(qs, axis1=1, axis2=2)
    se = 1.0 / np.sqrt(samples)
    assert abs(tr.mean()) < 4 * se, tr.mean()
    assert abs((tr ** 2).mean() - 1.0) < 6 * se * np.sqrt(2), (tr ** 2).mean()
    assert abs((qs[:, 0, 0] ** 2).mean() - 1 / n) < 0.01
    det_pos = (np.linalg.det(qs) > 0).mean()
    assert abs(det_pos - 0.5) < 4 * 0.5 * se, det_pos
    # And the same law as flax's QR-based draw: the first entry's quantiles agree.
    ref = np.stack([np.asarray(nn.initializers.orthogonal()(k, (n, n)))[0, 0]
                    for k in jax.random.split(jax.random.PRNGKey(2), 2000)])
    np.testing.assert_allclose(np.quantile(qs[:, 0, 0], [0.1, 0.25, 0.5, 0.75, 0.9]),
                               np.quantile(ref, [0.1, 0.25, 0.5, 0.75, 0.9]), atol=0.05)


CASES = [(algo, shared, seeds) for algo in C.ALGO_NAMES for shared in (True, False) for seeds in (1, 3)]


@pytest.mark.parametrize("algo, shared, seeds", CASES)
def test_no_run_initialises_with_a_lapack_call(algo, shared, seeds):
    # The hang's cause: a LAPACK custom call (batched under a vmap) in the init program. Every
    # algorithm, shared and independent agents, one and vmapped seeds: none may have one.
    cfg = C.load(CONFIG_DIR / "smoke" / "smax_3m.yaml",
                 [f"algo.name={algo}", f"network.share_agent_params={str(shared).lower()}",
                  f"network.agent_id={str(shared).lower()}", f"train.num_seeds={seeds}", "network.hidden=8"])
    trainer = FusedTrainer(cfg)
    init = jax.vmap(trainer._init) if seeds > 1 else trainer._init
    keys = jax.random.split(jax.random.PRNGKey(0), seeds) if seeds > 1 else jax.random.PRNGKey(0)
    text = jax.jit(init).lower(keys).as_text()
    assert "lapack" not in text.lower() and "custom_call" not in text, \
        [line for line in text.splitlines() if "custom_call" in line][:3]


def test_a_flax_orthogonal_under_vmap_would_be_caught():
    # The check above can fail: flax's own initializer, vmapped, lowers to a LAPACK QR.
    text = jax.jit(jax.vmap(lambda k: nn.initializers.orthogonal()(k, (8, 8)))).lower(
        jax.random.split(jax.random.PRNGKey(0), 3)).as_text()
    assert "lapack" in text.lower() or "custom_call" in text
