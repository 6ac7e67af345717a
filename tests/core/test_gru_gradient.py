"""The GRU's hoisted gradient (decadqn_core/networks/layers.py, `network.gru_products`): the same
function and gradient as autodiff of the per-step loop, with resets anywhere, for every GRU
the networks build, and chosen where the rule says."""
from __future__ import annotations

from helpers import learner_for, random_batch
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_authors_variants import cfg_of

from decadqn_core import config as C
from decadqn_core.algos import common as CM
from decadqn_core.algos import dec_adqn
from decadqn_core.networks.layers import ResetGRU, hoisted_gru, hoists
from decadqn_core.update import critic_hidden_size


def _problem(T, B, F, H, lead=(), seed=0):
    rng = np.random.default_rng(seed)
    rows = (*lead, B)
    firsts = rng.random((T, *rows)) < 0.15
    firsts[0, ..., 0] = True  # a reset at the first step: h0's gradient there must be 0
    firsts[-1, ..., 1 % B] = True  # and at the last
    f32 = lambda *s, scale=1.0: jnp.asarray(rng.normal(0, scale, s), jnp.float32)
    args = dict(h0=f32(*rows, H, scale=0.5), xs=f32(T, *rows, F), k_i=f32(F, 3 * H, scale=F ** -0.5),
                b_i=f32(3 * H, scale=0.3), k_h=f32(H, 3 * H, scale=H ** -0.5), b_hn=f32(H, scale=0.3))
    weights = (f32(T, *rows, H), f32(*rows, H))
    return args, jnp.asarray(firsts), weights


def _loss(gru, firsts, weights):
    w_ys, w_last = weights

    def loss(h0, xs, k_i, b_i, k_h, b_hn):
        last, ys = gru(h0, xs, firsts, k_i, b_i, k_h, b_hn)
        # Nonlinear in the outputs, so that every step's cotangent differs.
        return jnp.sum(jnp.sin(ys) * w_ys) + jnp.sum(last * w_last) ** 2
    return loss


def _per_step(h0, xs, firsts, k_i, b_i, k_h, b_hn):
    return ResetGRU(k_h.shape[0], products="per_step").apply(
        {"params": {"gru": {"cell": _cell(k_i, b_i, k_h, b_hn)}}}, h0, xs, firsts)


def _cell(k_i, b_i, k_h, b_hn):
    """flax GRUCell's parameter tree from the stacked kernels (ResetGRU's names)."""
    H = k_h.shape[0]
    split = lambda k: jnp.split(k, 3, -1)
    (ir, iz, in_), (bir, biz, bin_), (hr, hz, hn) = split(k_i), split(b_i), split(k_h)
    return {"ir": {"kernel": ir, "bias": bir}, "iz": {"kernel": iz, "bias": biz}, "in": {"kernel": in_, "bias": bin_},
            "hr": {"kernel": hr}, "hz": {"kernel": hz}, "hn": {"kernel": hn, "bias": b_hn[:H]}}


@pytest.mark.parametrize("T, B, F, H, lead", [(16, 4, 24, 8, ()), (9, 3, 5, 7, ()), (12, 2, 6, 6, (3,)),
                                              (1, 5, 8, 8, ())])
def test_the_hoisted_gradient_is_autodiff_of_the_per_step_loop(T, B, F, H, lead):
    args, firsts, weights = _problem(T, B, F, H, lead)
    names = list(args)
    ours = jax.jit(jax.value_and_grad(_loss(hoisted_gru, firsts, weights), argnums=tuple(range(6))))(*args.values())
    ref = jax.jit(jax.value_and_grad(_loss(_per_step, firsts, weights), argnums=tuple(range(6))))(*args.values())
    np.testing.assert_allclose(ours[0], ref[0], rtol=1e-6)
    for name, g, r in zip(names, ours[1], ref[1]):
        scale = float(jnp.max(jnp.abs(r)))
        assert scale > 0, name  # every input has a gradient to compare
        np.testing.assert_allclose(g, r, atol=2e-6 * scale, rtol=0, err_msg=name)
    # A reset at the first step cuts h0 off: its gradient there is exactly zero, in both.
    np.testing.assert_array_equal(ours[1][0][..., 0, :], 0.0)


def test_the_hoisted_forward_is_the_per_step_forward_bit_for_bit():
    args, firsts, _ = _problem(20, 6, 10, 12)
    a = jax.jit(hoisted_gru)(args["h0"], args["xs"], firsts, *[args[k] for k in ("k_i", "b_i", "k_h", "b_hn")])
    b = jax.jit(_per_step)(args["h0"], args["xs"], firsts, *[args[k] for k in ("k_i", "b_i", "k_h", "b_hn")])
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_vmapped_over_seeds_the_hoisted_gradient_is_each_seeds_own():
    # Vmapped seeds stack every parameter: custom_vjp's batching rule must keep them apart.
    problems = [_problem(10, 3, 6, 5, seed=s) for s in range(3)]
    firsts = problems[0][1]
    weights = problems[0][2]
    stack = lambda k: jnp.stack([p[0][k] for p in problems])
    grad = jax.grad(_loss(hoisted_gru, firsts, weights), argnums=(2, 4))
    batched = jax.jit(jax.vmap(grad))(*(stack(k) for k in problems[0][0]))
    for s, (args, _, _) in enumerate(problems):
        ref = jax.grad(_loss(_per_step, firsts, weights), argnums=(2, 4))(*args.values())
        for g, r in zip(batched, ref):
            np.testing.assert_allclose(g[s], r, atol=2e-6 * float(jnp.max(jnp.abs(r))), rtol=0)


def test_the_rule_and_the_option():
    assert hoists(32, 448, "auto")  # the authors' SMAX U: 32 sequences, 448 wide
    assert hoists(32, 64, "auto")
    assert hoists(96, 64, "auto")  # shared agents on SMAX 3m: 32 x 3 rows
    assert not hoists(384, 64, "auto")
    assert hoists(384, 64, "hoisted") and not hoists(4, 448, "per_step")
    with pytest.raises(C.ConfigError, match="network.gru_products"):
        cfg_of(network={"gru_products": "fast"})


def _hoisted_calls(fn, *args) -> int:
    # Traced without a gradient, each hoisted GRU is one custom_vjp call in the jaxpr.
    return str(jax.make_jaxpr(fn)(*args)).count("custom_vjp_call[")


@pytest.mark.parametrize("products, shared, history, calls", [("auto", True, "greedy", 2), ("auto", False, "taken", 3)])
def test_a_dec_adqn_update_is_the_same_with_either_gradient(products, shared, history, calls):
    # The climbing game's networks at B=12, hidden 8. The first case is the SMAX paper
    # preset's arrangement: shared agents, authors_code's greedy history. calls: the hoisted
    # GRUs of the loss. Shared agents' GRU has 12 x 2 agents' rows against an input of 8
    # (auto: per step); independent agents run one GRU each with 12 rows (auto: hoisted); U's
    # has 12 rows against an input of 32 (auto: hoisted): the online U's and, on the greedy
    # history, the target's (on the taken one the target U also evaluates the greedy action
    # from each step's carry: per step).
    network = {"gru_products": products, "share_agent_params": shared}
    learner, spec = learner_for(cfg_of(network=network, target_u_history=history))
    ref_learner, _ = learner_for(cfg_of(network=dict(network, gru_products="per_step"), target_u_history=history))
    batch = random_batch(spec, 12, 6, jax.random.PRNGKey(3), critic_hidden_size(learner), 8, first_every=4)
    state = learner.init(jax.random.PRNGKey(0))
    m = learner.model
    tm = CM.loss_view(m.cfg, CM.time_major(batch))
    assert _hoisted_calls(lambda p: dec_adqn.loss(m, p, state.target, tm)[0], state.params) == calls
    new, metrics = jax.jit(learner.update)(state, batch, jax.random.PRNGKey(0))
    ref, ref_metrics = jax.jit(ref_learner.update)(state, batch, jax.random.PRNGKey(0))
    for k in ("loss", "loss_u", "grad_norm"):
        np.testing.assert_allclose(metrics[k], ref_metrics[k], rtol=1e-5, err_msg=k)
    moved = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))), new.params, state.params)
    diff = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))), new.params, ref.params)
    assert max(jax.tree_util.tree_leaves(moved)) > 1e-4  # the update moved the parameters
    assert max(jax.tree_util.tree_leaves(diff)) < 1e-5
