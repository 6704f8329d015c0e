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

from pemjax.core.networks import Critic, Policy, agent_input_mask, with_agent_ids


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
        """``obs [..., N, obs_dim]`` -> network input ``[..., N, input_dim]``."""
        return with_agent_ids(obs, self.num_agents) if self.shared else obs

    def init(self, key):
        if self.shared:
            return self.policy.init(key, self.input_dim)
        keys = jax.random.split(key, self.num_agents)
        return jax.vmap(lambda k: self.policy.init(k, self.input_dim))(keys)

    def apply_all(self, params, x):
        """``x [B, N, input_dim]`` -> distribution parameters ``(out, std)`` each ``[B, N, action_dim]``."""
        mask = jnp.asarray(self.input_mask)
        if self.shared:
            # one big matmul over (samples x agents) rows rather than a vmap over agents
            lead = x.shape[:-1]
            flat = x.reshape((-1, x.shape[-1]))
            out, std = self.policy.apply(params, flat, jnp.broadcast_to(mask, x.shape).reshape(flat.shape))
            return out.reshape(lead + out.shape[-1:]), std.reshape(lead + std.shape[-1:])
        return jax.vmap(self.policy.apply, in_axes=(0, 1, 0), out_axes=1)(params, x, mask)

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
