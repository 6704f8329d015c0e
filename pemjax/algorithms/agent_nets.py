"""Per-agent networks of the off-policy family: one parameter set per agent stacked on a leading
axis (the default), or one shared set whose input gets the agent's one-hot id appended.

Inputs are padded observations ``[..., N, obs_dim]``; each agent's padding is masked away with its
static ``obs_mask`` (heterogeneous agents), as in the on-policy family's ``ActorSet``.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from pemjax.core.networks import PlainMLP, agent_input_mask, with_agent_ids


@dataclass(frozen=True)
class AgentMLP:
    module: PlainMLP
    num_agents: int
    obs_mask: np.ndarray   # [N, obs_dim]
    shared: bool = False

    @property
    def input_mask(self) -> np.ndarray:
        return agent_input_mask(self.obs_mask, self.shared)

    def _input(self, obs):
        return with_agent_ids(obs, self.num_agents) if self.shared else obs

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
