"""Rollouts (an inner ``lax.scan`` over time, environments vmapped) and GAE.

One rollout serves every environment and algorithm: agents' actors are applied through
``ActorSet`` (stacked parameters for heterogeneous-agent methods, one shared network for MAPPO).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from pemjax.core.networks import Critic, Policy, Seq, agent_input_mask, with_agent_ids


@dataclass(frozen=True)
class ActorSet:
    """How the N agents' actors map onto parameters.

    ``shared=False``: parameters carry a leading agent axis (HAPPO/HAA2C). ``shared=True``: one
    network for all agents, whose input gets the agent's one-hot id appended (MAPPO)."""
    policy: Policy
    num_agents: int
    shared: bool
    obs_mask: np.ndarray      # [N, obs_dim] real observation entries
    action_mask: np.ndarray   # [N, action_dim] real action entries / valid actions

    @property
    def input_mask(self) -> np.ndarray:
        return agent_input_mask(self.obs_mask, self.shared)

    @property
    def input_dim(self) -> int:
        return self.input_mask.shape[1]

    def actor_input(self, obs):
        """``obs [..., N, obs_dim]`` -> network input ``[..., N, input_dim]`` (a ``Seq``'s ``x`` likewise)."""
        if isinstance(obs, Seq):
            return obs.replace(x=self.actor_input(obs.x))
        return with_agent_ids(obs, self.num_agents) if self.shared else obs

    @staticmethod
    def agent_input(x_all, agent):
        """One agent's slice of the network input ``[B, N, D]`` -> ``[B, D]`` (a ``Seq``: its ``x``
        ``[B, T, N, D]`` and ``h0 [B, N, L, H]`` sliced, ``start`` shared)."""
        if isinstance(x_all, Seq):
            return Seq(x=jnp.take(x_all.x, agent, axis=2), h0=jnp.take(x_all.h0, agent, axis=1), start=x_all.start)
        return jnp.take(x_all, agent, axis=1)

    def init(self, key):
        if self.shared:
            return self.policy.init(key, self.input_dim)
        keys = jax.random.split(key, self.num_agents)
        return jax.vmap(lambda k: self.policy.init(k, self.input_dim))(keys)

    def initial_state(self, batch: int):
        """Zero hidden states of every agent's actor in ``batch`` environments, ``[batch, N, L, H]``."""
        return jnp.zeros((batch, self.num_agents) + self.policy.state_shape)

    def apply_all(self, params, x):
        """``x [B, N, input_dim]`` -> distribution parameters ``(out, std)`` each ``[B, N, action_dim]``;
        a ``Seq`` (``x [B, T, N, input_dim]``, ``h0 [B, N, L, H]``, ``start [B, T]``) -> each
        ``[B, T, N, action_dim]``."""
        mask = jnp.asarray(self.input_mask)
        if isinstance(x, Seq):
            b, t, n, d = x.x.shape
            if self.shared:   # agents as more sequences of the one network
                rows = Seq(x=x.x.swapaxes(1, 2).reshape((b * n, t, d)), h0=x.h0.reshape((b * n,) + x.h0.shape[2:]),
                           start=jnp.repeat(x.start, n, axis=0))
                out, std = self.policy.apply(params, rows, jnp.tile(mask, (b, 1))[:, None, :])
                back = lambda v: v.reshape((b, n, t) + v.shape[2:]).swapaxes(1, 2)
                return back(out), back(std)
            return jax.vmap(self.policy.apply, in_axes=(0, Seq(x=2, h0=1, start=None), 0), out_axes=2)(
                params, x, mask)
        if self.shared:
            # one big matmul over (samples x agents) rows rather than a vmap over agents
            lead = x.shape[:-1]
            flat = x.reshape((-1, x.shape[-1]))
            out, std = self.policy.apply(params, flat, jnp.broadcast_to(mask, x.shape).reshape(flat.shape))
            return out.reshape(lead + out.shape[-1:]), std.reshape(lead + std.shape[-1:])
        return jax.vmap(self.policy.apply, in_axes=(0, 1, 0), out_axes=1)(params, x, mask)

    def step_all(self, params, x, h, start):
        """One recurrent step of every agent: ``x [B, N, input_dim]``, ``h [B, N, L, H]``,
        ``start [B]`` -> ``(out, std, h')``."""
        mask = jnp.asarray(self.input_mask)
        if self.shared:
            b, n = x.shape[:2]
            out, std, h = self.policy.step(params, x.reshape((b * n,) + x.shape[2:]),
                                           jnp.broadcast_to(mask, x.shape).reshape((b * n, -1)),
                                           h.reshape((b * n,) + h.shape[2:]), jnp.repeat(start, n))
            back = lambda v: v.reshape((b, n) + v.shape[1:])
            return back(out), back(std), back(h)
        return jax.vmap(self.policy.step, in_axes=(0, 1, 0, 1, None), out_axes=1)(params, x, mask, h, start)

    def legal(self, avail=None):
        """The action mask to use: the static ``action_mask`` [N, A], and-ed with the environment's
        per-step legal actions ``avail [..., N, A]`` where it has them."""
        amask = jnp.asarray(self.action_mask)
        return amask if avail is None else jnp.logical_and(amask, avail)

    def act(self, key, params, obs, deterministic: bool = False, avail=None):
        """Actions and their log-probs for ``obs [B, N, obs_dim]`` (only legal actions when ``avail
        [B, N, A]`` is given)."""
        out, std = self.apply_all(params, self.actor_input(obs))
        amask = self.legal(avail)
        if deterministic:
            a = self.policy.mode(out, amask)
        else:
            a = self.policy.sample(key, out, std, amask)
        return a, self.policy.log_prob(a, out, std, amask)

    def act_step(self, key, params, obs, h, start, deterministic: bool = False, avail=None):
        """The recurrent ``act``: ``h [B, N, L, H]`` the actors' hidden states, ``start [B]`` True
        where an episode starts at ``obs``; returns ``(actions, log_probs, h')``."""
        out, std, h = self.step_all(params, self.actor_input(obs), h, start)
        amask = self.legal(avail)
        a = self.policy.mode(out, amask) if deterministic else self.policy.sample(key, out, std, amask)
        return a, self.policy.log_prob(a, out, std, amask), h


@flax.struct.dataclass
class Transition:
    obs: jnp.ndarray          # [E, N, obs_dim]
    global_state: jnp.ndarray  # [E, G]
    action: jnp.ndarray       # [E, N, A] or [E, N]
    log_prob: jnp.ndarray     # [E, N]
    value: jnp.ndarray        # [E] critic output (normalised scale)
    reward: jnp.ndarray       # [E] team reward
    terminated: jnp.ndarray   # [E]
    truncated: jnp.ndarray    # [E]
    final_global_state: jnp.ndarray  # [E, G] critic input of the state the step reached (pre-reset)
    episode_done: jnp.ndarray  # [E]
    episode_return: jnp.ndarray  # [E] team return of the episode that just ended (else 0)
    #: [E, N, A] legal actions when acting (environments with per-step masks), else None
    avail: Any = None
    # ---- recurrent policies only (else None) ----
    #: [E, N, L, H] the actors' hidden states carried into this step (before the reset at ``start``)
    actor_h: Any = None
    #: [E, L, H] the critic's hidden state carried into this step (likewise)
    critic_h: Any = None
    #: [E] True where an episode starts at this step's observation (the states are zeroed first)
    start: Any = None
    #: [E] the critic's value (normalised scale) of ``final_global_state`` with the hidden state
    #: this step left: the recurrent bootstrap value
    next_value: Any = None


@flax.struct.dataclass
class RecurrentCarry:
    """What a recurrent on-policy run carries from one rollout to the next (in ``RecurrentTrainState.rnn``):
    the actors' ``[E, N, L, H]`` and the critic's ``[E, L, H]`` hidden states, and ``start [E]``,
    True where the next observation starts an episode."""
    actor_h: jax.Array
    critic_h: jax.Array
    start: jax.Array


def team_reward(reward, how: str):
    return jnp.sum(reward, axis=-1) if how == "sum" else jnp.mean(reward, axis=-1)


def rollout(env, actors: ActorSet, critic: Critic, actor_params, critic_params, env_state, obs, key,
            length: int, reward_reduce: str):
    """Run ``length`` steps of ``E`` vmapped environments. Returns (env_state, obs, Transition[T, E]).
    An environment with per-step legal actions (an ``avail_actions(state)`` method) has its actions
    sampled among the legal ones, and the masks travel in ``Transition.avail`` to the update."""
    step_env = jax.vmap(env.step)
    global_state = jax.vmap(env.global_state)
    avail_of = jax.vmap(env.avail_actions) if hasattr(env, "avail_actions") else None

    def body(carry, _):
        env_state, obs, key = carry
        key, k_act, k_env = jax.random.split(key, 3)
        avail = None if avail_of is None else avail_of(env_state)
        action, log_prob = actors.act(k_act, actor_params, obs, avail=avail)
        gs = global_state(env_state)
        value = critic.apply(critic_params, gs)
        keys = jax.random.split(k_env, obs.shape[0])
        next_obs, env_state, reward, term, trunc, info = step_env(keys, env_state, action)
        tr = Transition(obs=obs, global_state=gs, action=action, log_prob=log_prob, value=value,
                        reward=team_reward(reward, reward_reduce), terminated=jnp.any(term, axis=-1),
                        truncated=jnp.any(trunc, axis=-1), final_global_state=info["final_global_state"],
                        episode_done=info["episode_done"], episode_return=info["episode_team_return"],
                        avail=avail)
        return (env_state, next_obs, key), tr

    (env_state, obs, _), traj = jax.lax.scan(body, (env_state, obs, key), None, length)
    return env_state, obs, traj


def rollout_recurrent(env, actors: ActorSet, critic: Critic, actor_params, critic_params, env_state, obs,
                      carry: RecurrentCarry, key, length: int, reward_reduce: str):
    """``rollout`` with recurrent actors and critic: the hidden states are carried through the
    steps per environment and agent (zeroed where an episode starts, inside the networks' step) and
    stored in the transitions, with each step's ``start`` flag and the bootstrap value of its
    final state. Returns ``(env_state, obs, carry, Transition[T, E])``."""
    step_env = jax.vmap(env.step)
    global_state = jax.vmap(env.global_state)
    avail_of = jax.vmap(env.avail_actions) if hasattr(env, "avail_actions") else None

    def body(c, _):
        env_state, obs, rc, key = c
        key, k_act, k_env = jax.random.split(key, 3)
        avail = None if avail_of is None else avail_of(env_state)
        action, log_prob, actor_h = actors.act_step(k_act, actor_params, obs, rc.actor_h, rc.start, avail=avail)
        gs = global_state(env_state)
        value, critic_h = critic.step(critic_params, gs, rc.critic_h, rc.start)
        keys = jax.random.split(k_env, obs.shape[0])
        next_obs, env_state, reward, term, trunc, info = step_env(keys, env_state, action)
        tr = Transition(obs=obs, global_state=gs, action=action, log_prob=log_prob, value=value,
                        reward=team_reward(reward, reward_reduce), terminated=jnp.any(term, axis=-1),
                        truncated=jnp.any(trunc, axis=-1), final_global_state=info["final_global_state"],
                        episode_done=info["episode_done"], episode_return=info["episode_team_return"],
                        avail=avail, actor_h=rc.actor_h, critic_h=rc.critic_h, start=rc.start)
        rc = RecurrentCarry(actor_h=actor_h, critic_h=critic_h, start=info["episode_done"])
        return (env_state, next_obs, rc, key), tr

    (env_state, obs, carry, _), traj = jax.lax.scan(body, (env_state, obs, carry, key), None, length)
    # the bootstrap values, batched over all steps after the scan: step t left the critic state that
    # step t + 1 carries in (before its reset), the last step the final carry's
    left = jnp.concatenate([traj.critic_h[1:], carry.critic_h[None]])
    t, e = traj.reward.shape
    next_value, _ = critic.step(critic_params, traj.final_global_state.reshape((t * e, -1)),
                                left.reshape((t * e,) + left.shape[2:]), jnp.zeros((t * e,), bool))
    return env_state, obs, carry, traj.replace(next_value=next_value.reshape((t, e)))


def chunked(x, chunk: int):
    """``[T, E, ...]`` -> ``[E * T / chunk, chunk, ...]``: each environment's steps cut into
    consecutive chunks of ``chunk`` steps (HARL's recurrent generator), chunk-major over time."""
    t, e = x.shape[:2]
    x = x.reshape((t // chunk, chunk, e) + x.shape[2:]).swapaxes(1, 2)
    return x.reshape((t // chunk * e, chunk) + x.shape[3:])


def chunk_starts(h, chunk: int):
    """``[T, E, ...]`` hidden states -> those at the first step of every chunk, ``[E * T / chunk, ...]``
    (in ``chunked``'s order)."""
    h = h[::chunk]
    return h.reshape((h.shape[0] * h.shape[1],) + h.shape[2:])


def gae(values, rewards, next_values, terminated, truncated, gamma: float, lam: float):
    """Generalised advantage estimation over ``[T, E]`` arrays (denormalised values).

    ``next_values[t]`` is V of the state step t reached *before* any auto-reset, so a truncated
    episode bootstraps from its final observation; a terminated one does not bootstrap; and the
    advantage recursion stops at every episode end."""
    done = jnp.logical_or(terminated, truncated)
    delta = rewards + gamma * next_values * (1.0 - terminated) - values

    def body(acc, x):
        d, dn = x
        acc = d + gamma * lam * (1.0 - dn) * acc
        return acc, acc

    _, adv = jax.lax.scan(body, jnp.zeros_like(values[0]), (delta, done.astype(values.dtype)), reverse=True)
    return adv, adv + values


def episode_stats(traj: Transition) -> Dict[str, Any]:
    n = jnp.sum(traj.episode_done)
    total = jnp.sum(jnp.where(traj.episode_done, traj.episode_return, 0.0))
    return {"episodes": n, "train_return": jnp.where(n > 0, total / jnp.maximum(n, 1), jnp.nan)}
