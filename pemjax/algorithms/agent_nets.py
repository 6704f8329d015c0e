"""Per-agent networks of the off-policy family: one parameter set per agent stacked on a leading
axis (the default), or one shared set whose input gets the agent's one-hot id appended.

Inputs are padded observations ``[..., N, obs_dim]``; each agent's padding is masked away with its
static ``obs_mask`` (heterogeneous agents), as in the on-policy family's ``ActorSet``.
"""
from __future__ import annotations

from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from pemjax.core.networks import PlainMLP, RecurrentQ, agent_input_mask, with_agent_ids


@dataclass(frozen=True)
class _AgentNets:
    """What both per-agent wrappers share: the network, the agents, their masks, sharing."""
    module: nn.Module
    num_agents: int
    obs_mask: np.ndarray   # [N, obs_dim]
    shared: bool = False

    @property
    def input_mask(self) -> np.ndarray:
        return agent_input_mask(self.obs_mask, self.shared)

    def _input(self, obs):
        return with_agent_ids(obs, self.num_agents) if self.shared else obs


@dataclass(frozen=True)
class AgentMLP(_AgentNets):
    module: PlainMLP

    def init(self, key):
        dim = self.input_mask.shape[1]
        x, m = jnp.zeros((dim,)), jnp.ones((dim,), bool)
        if self.shared:
            return self.module.init(key, x, m)
        return jax.vmap(lambda k: self.module.init(k, x, m))(jax.random.split(key, self.num_agents))

    def apply_all(self, params, obs):
        """``obs [..., N, obs_dim]`` -> ``[..., N, out]``."""
        x, mask = self._input(obs), jnp.asarray(self.input_mask)
        if self.shared:
            return self.module.apply(params, x, jnp.broadcast_to(mask, x.shape))
        return jax.vmap(self.module.apply, in_axes=(0, -2, 0), out_axes=-2)(params, x, mask)

    def apply_one(self, params_i, obs, agent):
        """Agent ``agent``'s network (``params_i``: its own slice, or the shared set) on
        ``obs [..., N, obs_dim]`` -> ``[..., out]``."""
        x = jnp.take(self._input(obs), agent, axis=-2)
        mask = jnp.asarray(self.input_mask)[agent]
        return self.module.apply(params_i, x, jnp.broadcast_to(mask, x.shape))


@dataclass(frozen=True)
class AgentRNN(_AgentNets):
    """``AgentMLP`` for a recurrent network (``RecurrentQ``): the agents' hidden states ``[..., N, L,
    H]`` travel with their inputs. Sequences are batch-major: ``obs [B, T, N, obs_dim]``, ``h0 [B, N,
    L, H]``, ``start [B, T]`` (True: the state is zeroed before that step)."""
    module: RecurrentQ

    @property
    def state_shape(self):
        """One agent's hidden state, ``(layers, hidden[-1])``."""
        return (self.module.layers, self.module.hidden[-1])

    def initial_state(self, batch: int):
        return jnp.zeros((batch, self.num_agents) + self.state_shape)

    def init(self, key):
        dim = self.input_mask.shape[1]
        args = (jnp.zeros((1, 1, dim)), jnp.ones((dim,), bool), jnp.zeros((1,) + self.state_shape),
                jnp.zeros((1, 1), bool))
        if self.shared:
            return self.module.init(key, *args)
        return jax.vmap(lambda k: self.module.init(k, *args))(jax.random.split(key, self.num_agents))

    def apply_seq(self, params, obs, h0, start):
        """Q values of every step, ``[B, T, N, out]``, and the final states ``[B, N, L, H]``."""
        x = jnp.swapaxes(self._input(obs), 0, 1)                                                # [T, B, N, D]
        t, b, n, d = x.shape
        mask = jnp.asarray(self.input_mask)
        start = jnp.swapaxes(start, 0, 1)                                                       # [T, B]
        if self.shared:   # agents fold into the batch
            q, h = self.module.apply(params, x.reshape(t, b * n, d), jnp.broadcast_to(mask, x.shape).reshape(t, b * n, d),
                                     h0.reshape((b * n,) + h0.shape[2:]),
                                     jnp.broadcast_to(start[..., None], (t, b, n)).reshape(t, b * n))
            q, h = q.reshape(t, b, n, -1), h.reshape(h0.shape)
        else:
            q, h = jax.vmap(lambda p, xi, m, hi: self.module.apply(p, xi, m, hi, start),
                            in_axes=(0, 2, 0, 1), out_axes=(2, 1))(params, x, mask, h0)
        return jnp.swapaxes(q, 0, 1), h

    def step(self, params, obs, h, start):
        """One step: ``obs [B, N, obs_dim]``, ``h [B, N, L, H]``, ``start [B]`` -> ``(q [B, N, out], h')``."""
        q, h = self.apply_seq(params, obs[:, None], h, start[:, None])
        return q[:, 0], h


def polyak(target, online, tau: float):
    """``(1 - tau) * target + tau * online`` leaf by leaf."""
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


class ContinuousActorCritic:
    """What the continuous learners (TD3, SAC) share: per-agent actors with ``heads x action_dim``
    outputs, the action box (``mid +- scale``), and twin centralized critics ``Q_k(s, a_1..a_N)``
    on the global state and the joint action."""

    def __init__(self, cfg, env, heads: int = 1):
        self.cfg = cfg
        self.n, self.adim = env.num_agents, env.action_dim
        self.amask = jnp.asarray(env.action_mask, jnp.float32)                 # [N, A]
        self.low, self.high = float(env.action_low), float(env.action_high)
        self.scale, self.mid = (self.high - self.low) / 2.0, (self.high + self.low) / 2.0
        hidden = tuple(cfg.hidden)
        self.actor = AgentMLP(PlainMLP(hidden, heads * self.adim, cfg.activation, cfg.layer_norm), self.n,
                              env.obs_mask)
        self.critic = PlainMLP(hidden, 1, cfg.activation)
        self.critic_in = env.global_state_dim + self.n * self.adim

    def squash(self, u, amask):
        """``mid + scale * tanh(u)`` in the action box, zero in padded dimensions (``amask``)."""
        return (self.mid + self.scale * jnp.tanh(u)) * amask

    def init_critics(self, key):
        """Twin critics: parameters stacked on a leading axis of 2."""
        x = jnp.zeros((self.critic_in,))
        return jax.vmap(lambda k: self.critic.init(k, x))(jax.random.split(key, 2))

    def q(self, critic_one, gs, actions):
        """One critic on the global state ``[B, G]`` and the joint action ``[B, N, A]`` -> ``[B]``."""
        x = jnp.concatenate([gs, actions.reshape(actions.shape[:-2] + (-1,))], axis=-1)
        return self.critic.apply(critic_one, x)[..., 0]

    def twin_q(self, critics, gs, actions):
        """Both critics -> ``[2, B]``."""
        return jax.vmap(self.q, in_axes=(0, None, None))(critics, gs, actions)
