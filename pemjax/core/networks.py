"""Actor and critic networks (flax.linen), shaped like HARL's MLP policies.

MLP: input LayerNorm ("feature normalization"), then ``Dense -> activation -> LayerNorm`` per
hidden layer, orthogonal init (gain sqrt(2) hidden, 0.01 policy head, 1 value head). The input
LayerNorm is *masked*: statistics use only the agent's real observation entries, so zero padding
of heterogeneous observations changes nothing.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Tuple

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from pemjax.core import distributions as D

_ACT = {"relu": nn.relu, "tanh": nn.tanh}


def orthogonal(scale: float = 1.0):
    """Orthogonal initializer (same distribution as flax's) without LAPACK.

    flax's version calls a batched QR (``lapack_sgeqrf``), which on a small CPU thread pool can
    deadlock when two of them run at once (each waits for sub-tasks no free worker picks up);
    that is exactly what ``vmap`` over seeds and agents produces. Gram-Schmidt with one
    re-orthogonalisation pass on a Gaussian matrix gives the Q factor with positive diag(R),
    i.e. a Haar-distributed orthogonal matrix, from matmuls only."""

    def init(key, shape, dtype=jnp.float32):
        rows, cols = int(np.prod(shape[:-1])), shape[-1]
        m, n = (rows, cols) if rows >= cols else (cols, rows)
        a = jax.random.normal(key, (m, n), jnp.float32)
        idx = jnp.arange(n)

        def column(j, q):
            v = a[:, j]
            for _ in range(2):  # "twice is enough" (Kahan/Parlett) for float32 accuracy
                v = v - q @ jnp.where(idx < j, q.T @ v, 0.0)
            return q.at[:, j].set(v / jnp.linalg.norm(v))

        q = jax.lax.fori_loop(0, n, column, jnp.zeros((m, n), jnp.float32))
        if rows < cols:
            q = q.T
        return (scale * q).reshape(shape).astype(dtype)

    return init


class MaskedLayerNorm(nn.Module):
    eps: float = 1e-5

    @nn.compact
    def __call__(self, x, mask):
        # select, not multiply: inf/NaN/huge padding times 0 would still poison the statistics
        x = jnp.where(mask, x, 0.0)
        m = mask.astype(x.dtype)
        n = jnp.maximum(jnp.sum(m, axis=-1, keepdims=True), 1.0)
        mu = jnp.sum(x * m, axis=-1, keepdims=True) / n
        var = jnp.sum(m * (x - mu) ** 2, axis=-1, keepdims=True) / n
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],))
        bias = self.param("bias", nn.initializers.zeros, (x.shape[-1],))
        return ((x - mu) * jax.lax.rsqrt(var + self.eps) * scale + bias) * m


class MLP(nn.Module):
    hidden: Sequence[int]
    activation: str = "relu"
    layer_norm: bool = True

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.Dense(h, kernel_init=orthogonal(np.sqrt(2)),
                         bias_init=nn.initializers.zeros)(x)
            x = _ACT[self.activation](x)
            if self.layer_norm:
                x = nn.LayerNorm(epsilon=1e-5)(x)
        return x


@flax.struct.dataclass
class Seq:
    """A minibatch of sequences for a recurrent network, batch-major: ``x [B, T, ...]`` the inputs,
    ``h0 [B, ..., L, H]`` the hidden state the sequence starts from (as stored by the rollout, before
    any reset), ``start [B, T]`` True where an episode starts at that step (the hidden state is
    zeroed before the step, as HARL's masks do)."""
    x: jax.Array
    h0: jax.Array
    start: jax.Array


def gru_cell(w_i, w_h, b_i, b_h, x, h):
    """One step of PyTorch's (and HARL's) GRU: gates ``r, z`` and candidate ``n`` from the input's
    ``x @ w_i + b_i`` and the state's ``h @ w_h + b_h`` (each ``[..., 3H]`` in the order r, z, n),
    ``n = tanh(i_n + r * h_n)``, ``h' = (1 - z) * n + z * h``."""
    gi, gh = x @ w_i + b_i, h @ w_h + b_h
    i_r, i_z, i_n = jnp.split(gi, 3, axis=-1)
    h_r, h_z, h_n = jnp.split(gh, 3, axis=-1)
    r, z = jax.nn.sigmoid(i_r + h_r), jax.nn.sigmoid(i_z + h_z)
    n = jnp.tanh(i_n + r * h_n)
    return (1.0 - z) * n + z * h


class GRUStack(nn.Module):
    """``layers`` stacked GRU cells over time (HARL's ``RNNLayer``: orthogonal weights, zero
    biases), the state zeroed wherever an episode starts, then a LayerNorm on the top layer's
    output (``out_norm``; PyMARL's RNN agent has none). Time-major: ``x [T, B, F]``, ``h0 [B, L, H]``,
    ``start [T, B]`` -> ``(y [T, B, H], h_T)``."""
    features: int
    layers: int = 1
    out_norm: bool = True

    @nn.compact
    def __call__(self, x, h0, start):
        hdim = self.features
        cells = []
        for layer in range(self.layers):
            fan_in = x.shape[-1] if layer == 0 else hdim
            cells.append((self.param(f"w_i{layer}", orthogonal(1.0), (fan_in, 3 * hdim)),
                          self.param(f"w_h{layer}", orthogonal(1.0), (hdim, 3 * hdim)),
                          self.param(f"b_i{layer}", nn.initializers.zeros, (3 * hdim,)),
                          self.param(f"b_h{layer}", nn.initializers.zeros, (3 * hdim,))))

        def step(h, inp):
            x_t, s_t = inp
            h = jnp.where(s_t[..., None, None], 0.0, h)
            y, new = x_t, []
            for layer, cell in enumerate(cells):
                y = gru_cell(*cell, y, h[..., layer, :])
                new.append(y)
            return jnp.stack(new, axis=-2), y

        h_t, ys = jax.lax.scan(step, h0, (x, start))
        return (nn.LayerNorm(epsilon=1e-5)(ys) if self.out_norm else ys), h_t


class Actor(nn.Module):
    """HARL's actor: input LayerNorm, MLP, (``recurrent_layers`` > 0: a GRU stack of width
    ``hidden[-1]``), the action head. Feed-forward: ``(obs, obs_mask) -> (out, std)``; recurrent
    (time-major, see ``GRUStack``): ``(obs [T, B, D], obs_mask, h0, start) -> ((out, std), h_T)``."""
    action_dim: int
    continuous: bool
    hidden: Sequence[int] = (128, 128)
    activation: str = "relu"
    layer_norm: bool = True
    std_x_coef: float = 1.0
    std_y_coef: float = 0.5
    recurrent_layers: int = 0

    @nn.compact
    def __call__(self, obs, obs_mask, h0=None, start=None):
        x = MaskedLayerNorm()(obs, obs_mask) if self.layer_norm else obs * obs_mask
        x = MLP(self.hidden, self.activation, self.layer_norm)(x)
        if self.recurrent_layers:
            x, h_t = GRUStack(self.hidden[-1], self.recurrent_layers)(x, h0, start)
        out = nn.Dense(self.action_dim, kernel_init=orthogonal(0.01),
                       bias_init=nn.initializers.zeros)(x)
        if self.continuous:
            log_std = self.param("log_std", nn.initializers.constant(self.std_x_coef), (self.action_dim,))
            std = jax.nn.sigmoid(log_std / self.std_x_coef) * self.std_y_coef
            dist = (out, jnp.broadcast_to(std, out.shape))
        else:
            dist = (out, jnp.ones_like(out))
        return (dist, h_t) if self.recurrent_layers else dist


class Critic(nn.Module):
    """HARL's centralized V critic on the global state: LayerNorm, MLP, (``recurrent_layers`` > 0:
    a GRU stack, time-major as ``Actor``'s: ``(state, h0, start) -> (v, h_T)``), the value head."""
    hidden: Sequence[int] = (128, 128)
    activation: str = "relu"
    layer_norm: bool = True
    recurrent_layers: int = 0

    @nn.compact
    def __call__(self, state, h0=None, start=None):
        x = nn.LayerNorm(epsilon=1e-5)(state) if self.layer_norm else state
        x = MLP(self.hidden, self.activation, self.layer_norm)(x)
        if self.recurrent_layers:
            x, h_t = GRUStack(self.hidden[-1], self.recurrent_layers)(x, h0, start)
        v = nn.Dense(1, kernel_init=orthogonal(1.0), bias_init=nn.initializers.zeros)(x)
        return (v[..., 0], h_t) if self.recurrent_layers else v[..., 0]

    @property
    def state_shape(self) -> Tuple[int, int]:
        """The hidden state of one sequence, ``(recurrent_layers, hidden[-1])``."""
        return (self.recurrent_layers, self.hidden[-1])

    def init_params(self, key, state_dim: int):
        if not self.recurrent_layers:
            return self.init(key, jnp.zeros((state_dim,)))
        return self.init(key, jnp.zeros((1, 1, state_dim)), jnp.zeros((1,) + self.state_shape),
                         jnp.zeros((1, 1), bool))

    def values(self, params, state):
        """V of ``state [..., G]``, or of every step of a ``Seq`` (``x [B, T, G]`` -> ``[B, T]``)."""
        if isinstance(state, Seq):
            v, _ = self.apply(params, state.x.swapaxes(0, 1), state.h0, state.start.swapaxes(0, 1))
            return v.swapaxes(0, 1)
        return self.apply(params, state)

    def step(self, params, state, h, start):
        """One recurrent step: ``state [B, G]``, ``h [B, L, H]``, ``start [B]`` -> ``(v [B], h')``."""
        v, h = self.apply(params, state[None], h, start[None])
        return v[0], h


@dataclass(frozen=True)
class Policy:
    """Static description of one actor network plus its (masked) action distribution."""
    module: Actor
    continuous: bool

    @property
    def recurrent(self) -> bool:
        return bool(self.module.recurrent_layers)

    @property
    def state_shape(self) -> Tuple[int, int]:
        """The hidden state of one agent's actor, ``(recurrent_layers, hidden[-1])``."""
        return (self.module.recurrent_layers, self.module.hidden[-1])

    def init(self, key, obs_dim: int):
        if not self.recurrent:
            return self.module.init(key, jnp.zeros((obs_dim,)), jnp.ones((obs_dim,), bool))
        return self.module.init(key, jnp.zeros((1, 1, obs_dim)), jnp.ones((obs_dim,), bool),
                                jnp.zeros((1,) + self.state_shape), jnp.zeros((1, 1), bool))

    def apply(self, params, obs, obs_mask) -> Tuple[jax.Array, jax.Array]:
        """Distribution parameters of ``obs [..., D]``, or of every step of a ``Seq`` of
        observations (``x [B, T, D]`` -> each ``[B, T, A]``; ``obs_mask`` broadcastable to ``x``)."""
        if isinstance(obs, Seq):
            mask = jnp.broadcast_to(obs_mask, obs.x.shape).swapaxes(0, 1)
            (out, std), _ = self.module.apply(params, obs.x.swapaxes(0, 1), mask, obs.h0,
                                              obs.start.swapaxes(0, 1))
            return out.swapaxes(0, 1), std.swapaxes(0, 1)
        return self.module.apply(params, obs, obs_mask)

    def step(self, params, obs, obs_mask, h, start):
        """One recurrent step: ``obs [B, D]``, ``h [B, L, H]``, ``start [B]`` -> ``(out, std, h')``."""
        (out, std), h = self.module.apply(params, obs[None], obs_mask, h, start[None])
        return out[0], std[0], h

    def sample(self, key, out, std, amask):
        if self.continuous:
            return D.gaussian_sample(key, out, std, amask)
        return D.categorical_sample(key, out, amask)

    def mode(self, out, amask):
        if self.continuous:
            return jnp.where(amask, out, 0.0)
        return D.categorical_mode(out, amask)

    def log_prob(self, action, out, std, amask):
        if self.continuous:
            return D.gaussian_log_prob(action, out, std, amask)
        return D.categorical_log_prob(action, out, amask)

    def entropy(self, out, std, amask):
        if self.continuous:
            return D.gaussian_entropy(std, amask)
        return D.categorical_entropy(out, amask)

    def kl(self, out0, std0, out1, std1, amask):
        """``KL(pi_0 || pi_1)`` per sample, over the valid action entries."""
        if self.continuous:
            return D.gaussian_kl(out0, std0, out1, std1, amask)
        return D.categorical_kl(out0, out1, amask)


# ---- the off-policy family's networks (HARL's plain MLPs: no LayerNorm unless asked) -------------
def torch_linear_init():
    """PyTorch's default ``nn.Linear`` kernel init (uniform +-1/sqrt(fan_in)), which HARL's
    off-policy networks keep; biases start at zero here."""
    return nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


class PlainMLP(nn.Module):
    """``Dense -> activation`` per hidden layer, then a ``Dense(out)`` head; optional input mask."""
    hidden: Sequence[int]
    out: int
    activation: str = "relu"
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x, mask=None):
        if mask is not None:
            x = MaskedLayerNorm()(x, mask) if self.layer_norm else jnp.where(mask, x, 0.0)
        for h in self.hidden:
            x = _ACT[self.activation](nn.Dense(h, kernel_init=torch_linear_init())(x))
        return nn.Dense(self.out, kernel_init=torch_linear_init())(x)


class RecurrentQ(nn.Module):
    """PyMARL's RNN agent: ``Dense -> activation`` per hidden layer (the first is PyMARL's ``fc1``),
    ``layers`` GRU cells of width ``hidden[-1]`` (``GRUStack`` without its output LayerNorm), a
    ``Dense(out)`` head of Q values; the input masked as ``PlainMLP``'s. Time-major as ``GRUStack``:
    ``(x [T, B, D], mask, h0 [B, L, H], start [T, B]) -> (q [T, B, out], h_T)``."""
    hidden: Sequence[int]
    out: int
    activation: str = "relu"
    layer_norm: bool = False
    layers: int = 1

    @nn.compact
    def __call__(self, x, mask, h0, start):
        x = MaskedLayerNorm()(x, mask) if self.layer_norm else jnp.where(mask, x, 0.0)
        for h in self.hidden:
            x = _ACT[self.activation](nn.Dense(h, kernel_init=torch_linear_init())(x))
        y, h_t = GRUStack(self.hidden[-1], self.layers, out_norm=False)(x, h0, start)
        return nn.Dense(self.out, kernel_init=torch_linear_init())(y), h_t


class QMixer(nn.Module):
    """QMIX's monotonic mixer (Rashid et al., 2018): ``Q_tot = w2 . elu(W1 q + b1) + b2`` with
    ``W1 = |hyper_w1(s)|``, ``w2 = |hyper_w2(s)|`` (non-negative, so dQ_tot/dq_i >= 0), ``b1`` linear
    in ``s`` and ``b2`` a one-hidden-layer MLP of ``s``. ``q [..., N]``, ``state [..., G]``."""
    num_agents: int
    embed: int = 32
    hyper_hidden: int = 64
    #: multiplies the initial kernels of the two weight-generating output layers (``hyper_w1``,
    #: ``hyper_w2``; 1 = flax's default LeCun normal). A small scale starts the mixer with small
    #: mixing weights, so that ``W1 q`` stays out of the ELU's saturated range when the agents'
    #: values are large and negative
    init_scale: float = 1.0

    @nn.compact
    def __call__(self, q, state):
        n, e = self.num_agents, self.embed
        out_init = nn.initializers.variance_scaling(self.init_scale ** 2, "fan_in", "truncated_normal")
        h1 = nn.relu(nn.Dense(self.hyper_hidden, name="hyper_w1_hidden")(state))
        w1 = jnp.abs(nn.Dense(e * n, name="hyper_w1", kernel_init=out_init)(h1)).reshape(state.shape[:-1] + (n, e))
        b1 = nn.Dense(e, name="hyper_b1")(state)
        hidden = nn.elu(jnp.einsum("...n,...ne->...e", q, w1) + b1)
        h2 = nn.relu(nn.Dense(self.hyper_hidden, name="hyper_w2_hidden")(state))
        w2 = jnp.abs(nn.Dense(e, name="hyper_w2", kernel_init=out_init)(h2))
        b2 = nn.Dense(1, name="hyper_b2")(nn.relu(nn.Dense(e, name="hyper_b2_hidden")(state)))[..., 0]
        return jnp.sum(hidden * w2, axis=-1) + b2


def agent_input_mask(obs_mask: np.ndarray, shared: bool) -> np.ndarray:
    """The real entries of each agent's network input ``[N, in_dim]``: its ``obs_mask``, plus the
    one-hot id entries (all real) when the network is shared (see ``with_agent_ids``)."""
    if not shared:
        return obs_mask
    return np.concatenate([obs_mask, np.ones((obs_mask.shape[0], obs_mask.shape[0]), bool)], axis=1)


def with_agent_ids(obs, num_agents: int):
    """``obs [..., N, D]`` with each agent's one-hot id appended: ``[..., N, D + N]`` (the input of a
    network shared by all agents)."""
    ids = jnp.broadcast_to(jnp.eye(num_agents, dtype=obs.dtype), obs.shape[:-1] + (num_agents,))
    return jnp.concatenate([obs, ids], axis=-1)
