"""Value-factorization mixers of the baselines: QMIX (monotonic hypernetwork) and QPLEX
(duplex dueling with attention-weighted advantages). Both map per-agent utilities and the
global state to Q_tot, and both keep IGM: QMIX by monotonicity in every Q_i, QPLEX by
positive weights on non-positive advantages."""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from decadqn_core.networks.init import orthogonal


def _flat_state(state, lead_ndim):
    return state.reshape((*state.shape[:lead_ndim], -1)).astype(jnp.float32)


class QMixMixer(nn.Module):
    num_agents: int
    embed_dim: int = 64
    hypernet_hidden: int = 256
    init_scale: float = 0.001

    @nn.compact
    def __call__(self, q, state):
        """q [..., N] chosen utilities, state [..., *s] -> Q_tot [...]."""
        s = _flat_state(state, q.ndim - 1)
        init = orthogonal(self.init_scale)

        # Both layers of every hypernetwork start at orthogonal(init_scale), as JaxMARL's qmix_rnn.py.
        def hyper(out, hidden, name):
            x = nn.relu(nn.Dense(hidden, kernel_init=init, name=f"{name}_0")(s))
            return nn.Dense(out, kernel_init=init, name=f"{name}_1")(x)

        w1 = jnp.abs(hyper(self.num_agents * self.embed_dim, self.hypernet_hidden, "hyper_w1"))
        w1 = w1.reshape((*q.shape[:-1], self.num_agents, self.embed_dim))
        b1 = nn.Dense(self.embed_dim, kernel_init=init, name="hyper_b1")(s)
        hidden = nn.elu(jnp.einsum("...n,...ne->...e", q, w1) + b1)
        w2 = jnp.abs(hyper(self.embed_dim, self.hypernet_hidden, "hyper_w2"))
        b2 = hyper(1, self.embed_dim, "hyper_b2")[..., 0]
        return jnp.sum(hidden * w2, -1) + b2


class TorchLinear(nn.Module):
    """A Dense layer initialised as torch's `nn.Linear`: kernel and bias both U(-1/sqrt(fan_in),
    1/sqrt(fan_in)) (kaiming_uniform with a=sqrt(5) for the kernel). QPLEX's reference code
    (pymarl `dmaq_general`, `DMAQ_SI_Weight`) keeps that default everywhere; flax's Dense
    default (lecun_normal kernel, zero bias) has sqrt(3) times the kernel's spread, which
    compounds through the products of the weighted head and the attention weights."""

    features: int
    # "reference": torch's default; "authors": orthogonal(1) kernel, zero bias (the authors'
    # qplex_rnn2.py). Same parameter names and shapes either way.
    init_style: str = "reference"

    @nn.compact
    def __call__(self, x):
        fan_in = x.shape[-1]
        bound = 1.0 / float(fan_in) ** 0.5
        uniform = lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -bound, bound)
        if self.init_style == "authors":
            kernel_init, bias_init = orthogonal(1.0), nn.initializers.zeros
        else:
            kernel_init = bias_init = uniform
        kernel = self.param("kernel", kernel_init, (fan_in, self.features))
        bias = self.param("bias", bias_init, (self.features,))
        return x @ kernel + bias


def _mlp(x, widths, name, init="reference"):
    for i, w in enumerate(widths[:-1]):
        x = nn.relu(TorchLinear(w, init, name=f"{name}_{i}")(x))
    return TorchLinear(widths[-1], init, name=f"{name}_{len(widths) - 1}")(x)


class _SIKernel(nn.Module):
    """One kernel of lambda: |key(s)| * sigmoid(agents(s)) * sigmoid(action(s, u))."""

    num_agents: int
    layers: int
    embed: int
    init_style: str = "reference"

    @nn.compact
    def __call__(self, s, su):
        hidden = [self.embed] * (self.layers - 1)
        key = jnp.abs(_mlp(s, hidden + [1], "key", self.init_style)) + 1e-10
        agents = nn.sigmoid(_mlp(s, hidden + [self.num_agents], "agents", self.init_style))
        action = nn.sigmoid(_mlp(su, hidden + [self.num_agents], "action", self.init_style))
        return key * agents * action


class QPlexSIWeight(nn.Module):
    """lambda_i(s, u) > 0: a sum over `num_kernel` kernels of |key(s)| * sigmoid(agents(s)) *
    sigmoid(action(s, u)), each extractor an MLP of `layers` layers (QPLEX's DMAQ_SI_Weight).

    The kernels are one module vmapped over a leading kernel axis of every parameter (each
    kernel its own initialisation key): the same function and initial distribution as K
    separate extractors, in a program about K times smaller, which XLA compiles in a
    fraction of the time (the paper's 10 kernels x 3 extractors x 3 layers were 90 layers)."""

    num_agents: int
    num_kernel: int
    layers: int
    embed: int
    init_style: str = "reference"

    @nn.compact
    def __call__(self, s, u_onehot):
        su = jnp.concatenate([s, u_onehot], -1)
        kernels = nn.vmap(_SIKernel, variable_axes={"params": 0}, split_rngs={"params": True},
                          in_axes=None, out_axes=0, axis_size=self.num_kernel)
        return jnp.sum(kernels(self.num_agents, self.layers, self.embed, self.init_style, name="kernels")(s, su), 0)


class QPlexMixer(nn.Module):
    """QPLEX's duplex dueling mixer, as its reference code (PyMARL `dmaq_general`) defines it.

    Transformed utilities Q_i' = w_i(s) Q_i + b_i(s) and V_i' = w_i(s) V_i + b_i(s), w_i > 0;
    Q_tot = sum_i Q_i' + sum_i (lambda_i(s, u) - 1) * stopgrad(Q_i' - V_i'). Its value is
    sum_i V_i' + sum_i lambda_i A_i' with A_i' = Q_i' - V_i' <= 0 (zero at the greedy action),
    so the joint greedy action is the tuple of individual greedy ones; the stopped advantage
    means the utilities are trained through the additive part only.
    """

    num_agents: int
    num_actions: int
    num_kernel: int = 10
    adv_hypernet_layers: int = 3
    adv_hypernet_embed: int = 64
    hypernet_embed: int = 64
    init_style: str = "reference"  # algo.qplex_init

    def setup(self):
        n, e, i = self.num_agents, self.hypernet_embed, self.init_style
        # Every layer starts as torch's nn.Linear default, as the reference's (TorchLinear).
        self.hyper_w_final = [TorchLinear(e, i, name="hyper_w_final_0"), TorchLinear(n, i, name="hyper_w_final_1")]
        self.hyper_v = [TorchLinear(e, i, name="V_0"), TorchLinear(n, i, name="V_1")]
        self.si_weight = QPlexSIWeight(n, self.num_kernel, self.adv_hypernet_layers, self.adv_hypernet_embed, i)

    def transform(self, state, lead_ndim):
        """(w [..., N] > 0, b [..., N]) of the weighted head."""
        s = _flat_state(state, lead_ndim)
        w = jnp.abs(self.hyper_w_final[1](nn.relu(self.hyper_w_final[0](s)))) + 1e-10
        b = self.hyper_v[1](nn.relu(self.hyper_v[0](s)))
        return w, b

    def weights(self, state, action):
        """lambda [..., N] for joint actions `action` [..., N]."""
        s = _flat_state(state, action.ndim - 1)
        u = jax.nn.one_hot(action, self.num_actions).reshape((*action.shape[:-1], -1))
        return self.si_weight(s, u)

    def __call__(self, q, v, state, action):
        """q, v [..., N] chosen utilities and max utilities; state [..., *s]; action [..., N]."""
        w, b = self.transform(state, q.ndim - 1)
        q_t, v_t = w * q + b, w * v + b
        adv = jax.lax.stop_gradient(q_t - v_t)
        return jnp.sum(q_t, -1) + jnp.sum((self.weights(state, action) - 1.0) * adv, -1)
