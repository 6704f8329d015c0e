"""Environment wrappers: auto-reset and episode statistics.

Both are pure array transforms (jit/vmap-able, no host round-trips) and expose the wrapped
environment's static metadata unchanged, so a trainer cannot tell a wrapped env from a bare one
except by the extra ``info`` entries. Typical use (statistics outermost)::

    env = EpisodeStatsWrapper(AutoResetWrapper(envs.make("spread")))
"""
from __future__ import annotations

from typing import Any, Callable, Dict, Tuple

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import MultiAgentEnv

# Everything a trainer may read off an environment. Listed explicitly because MultiAgentEnv
# defines class-level defaults (name, action_low, ...) and derived properties (obs_mask, ...)
# that would otherwise shadow the inner environment's values instead of reaching __getattr__.
_DELEGATED = (
    "name", "num_agents", "obs_dims", "action_dims", "continuous", "max_steps",
    "action_low", "action_high", "agent_names", "obs_dim", "action_dim", "heterogeneous",
    "obs_mask", "action_mask", "global_state_dim",
)


def _delegate(attr: str) -> property:
    return property(lambda self: getattr(self._env, attr), doc=f"``{attr}`` of the wrapped env.")


class Wrapper(MultiAgentEnv):  # metadata properties are attached below the class
    """Base wrapper: forwards metadata and helpers to ``env``. Subclasses that change the state
    type override :meth:`inner_state` so that ``global_state`` / ``observe`` keep working."""

    def __init__(self, env: MultiAgentEnv):
        if not isinstance(env, MultiAgentEnv):
            raise TypeError(f"{type(self).__name__} wraps a envs.MultiAgentEnv; got {type(env).__name__} "
                            f"(build one with envs.make(name))")
        self._env = env

    def __getattr__(self, attr: str) -> Any:
        # Only reached for attributes not found normally: env-specific extras (e.g. ``draw``).
        if attr == "_env":  # not yet set (copy/pickle): avoid infinite recursion
            raise AttributeError(attr)
        value = getattr(self._env, attr)
        if attr == "avail_actions":  # per-step legal actions read the inner env's own state
            return lambda state: value(self.inner_state(state))
        return value

    @property
    def unwrapped(self) -> MultiAgentEnv:
        """The innermost, unwrapped environment."""
        env = self._env
        return env.unwrapped if isinstance(env, Wrapper) else env

    def inner_state(self, state: Any) -> Any:
        """The wrapped environment's state inside this wrapper's ``state``."""
        return state

    def unwrap_state(self, state: Any) -> Any:
        """The innermost environment's state (what ``self.unwrapped`` understands)."""
        inner = self.inner_state(state)
        return self._env.unwrap_state(inner) if isinstance(self._env, Wrapper) else inner

    def reset(self, key: jax.Array) -> Tuple[jax.Array, Any]:
        return self._env.reset(key)

    def step(self, key: jax.Array, state: Any, actions: jax.Array):
        return self._env.step(key, state, actions)

    def global_state(self, state: Any) -> jax.Array:
        return self._env.global_state(self.inner_state(state))

    def observe(self, state: Any) -> jax.Array:
        return self._env.observe(self.inner_state(state))

    def check_actions(self, actions) -> jax.Array:
        return self._env.check_actions(actions)

    def sample_actions(self, key: jax.Array) -> jax.Array:
        return self._env.sample_actions(key)

    def pad_obs(self, per_agent) -> jax.Array:
        return self._env.pad_obs(per_agent)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._env!r})"


for _attr in _DELEGATED:
    setattr(Wrapper, _attr, _delegate(_attr))
del _attr


def _select(pred: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Leaf-wise ``where`` over two pytrees of the same structure (scalar ``pred``)."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


class AutoResetWrapper(Wrapper):
    """Starts a new episode as soon as one ends (any agent terminated or truncated).

    The returned ``obs`` / ``state`` then belong to the fresh episode, while ``reward``,
    ``terminated``, ``truncated`` and the inner ``info`` entries are those of the step that ended
    the old one, so the trainer can tell truncation (bootstrap) from termination (don't).
    ``info["final_obs"]`` ``[N, obs_dim]`` and ``info["final_global_state"]``
    ``[global_state_dim]`` are the observation and critic input that step produced — the values
    to bootstrap from; on steps that end nothing they equal the returned ones. An env with per-step
    legal actions also gets ``info["final_avail"]`` ``[N, A]``, the legal actions in that state.

    The step key is split in two: one half steps the inner env, the other seeds the reset, so a
    wrapped rollout is a deterministic function of its keys. The reset is computed every step and
    selected with ``where`` (under ``vmap`` a ``cond`` would compute both branches anyway).
    """

    def step(self, key: jax.Array, state: Any, actions: jax.Array):
        step_key, reset_key = jax.random.split(key)
        obs, next_state, reward, terminated, truncated, info = self._env.step(step_key, state, actions)
        done = jnp.any(terminated | truncated)
        reset_obs, reset_state = self._env.reset(reset_key)
        info = dict(info)
        info["final_obs"] = obs
        info["final_global_state"] = self._env.global_state(next_state)
        if hasattr(self._env, "avail_actions"):
            info["final_avail"] = self._env.avail_actions(next_state)
        obs = jnp.where(done, reset_obs, obs)
        next_state = _select(done, reset_state, next_state)
        return obs, next_state, reward, terminated, truncated, info


@struct.dataclass
class EpisodeStatsState:
    env_state: Any
    #: team return (sum over agents) accumulated in the running episode
    team_return: jax.Array
    #: steps taken in the running episode
    length: jax.Array


class EpisodeStatsWrapper(Wrapper):
    """Adds per-episode statistics to ``info`` on the step that ends an episode (0 elsewhere):

    - ``episode_done``: scalar bool, an episode ended on this step;
    - ``episode_team_return``: sum of all agents' rewards over the episode;
    - ``episode_agent_return_mean``: team return / number of agents;
    - ``episode_length``: number of steps of the episode;
    - ``episode_normalized_return``: the inner ``info["normalized_return"]`` of the final step,
      present only when the inner env reports that key (e.g. SAR);
    - ``episode_won``: the inner ``info["won"]`` of the final step, present only when the inner env
      reports that key (the StarCraft-like battles);
    - ``episode_<name>`` for every ``name`` of the inner env's ``episode_metrics`` (a tuple of its
      ``info`` keys, e.g. SAR's detection and collision counts): that entry of the final step.

    Use it outermost, around :class:`AutoResetWrapper`; the counters restart on their own at
    every episode end, whatever is inside.
    """

    def inner_state(self, state: EpisodeStatsState) -> Any:
        return state.env_state

    def reset(self, key: jax.Array) -> Tuple[jax.Array, EpisodeStatsState]:
        obs, env_state = self._env.reset(key)
        return obs, EpisodeStatsState(env_state=env_state,
                                      team_return=jnp.zeros((), jnp.float32),
                                      length=jnp.zeros((), jnp.int32))

    def step(self, key: jax.Array, state: EpisodeStatsState, actions: jax.Array):
        obs, env_state, reward, terminated, truncated, info = self._env.step(key, state.env_state, actions)
        done = jnp.any(terminated | truncated)
        team_return = state.team_return + jnp.sum(reward).astype(jnp.float32)
        length = state.length + 1
        info = dict(info)
        info["episode_done"] = done
        info["episode_team_return"] = jnp.where(done, team_return, 0.0)
        info["episode_agent_return_mean"] = jnp.where(done, team_return / self.num_agents, 0.0)
        info["episode_length"] = jnp.where(done, length, 0)
        if "normalized_return" in info:
            info["episode_normalized_return"] = jnp.where(
                done, jnp.asarray(info["normalized_return"], jnp.float32), 0.0)
        if "won" in info:
            info["episode_won"] = done & jnp.asarray(info["won"], bool)
        for name in getattr(self._env, "episode_metrics", ()):
            info[f"episode_{name}"] = jnp.where(done, jnp.asarray(info[name], jnp.float32), 0.0)
        state = EpisodeStatsState(env_state=env_state,
                                  team_return=jnp.where(done, 0.0, team_return),
                                  length=jnp.where(done, 0, length))
        return obs, state, reward, terminated, truncated, info


def wrap_for_training(env: MultiAgentEnv) -> EpisodeStatsWrapper:
    """The standard stack a trainer uses: statistics around auto-reset."""
    return EpisodeStatsWrapper(AutoResetWrapper(env))


__all__ = ["Wrapper", "AutoResetWrapper", "EpisodeStatsWrapper", "EpisodeStatsState",
           "wrap_for_training"]


def first_episodes(env, policy: Callable[..., jax.Array], keys: jax.Array, *policy_args) -> Dict[str, jax.Array]:
    """Run ``policy(key, obs, *args)`` on fresh episodes of ``env``, one per key (each ``policy_args``
    array has the same leading axis and is vmapped with the keys), for ``env.max_steps`` steps, and
    return each episode's first-episode statistics of :class:`EpisodeStatsWrapper`: ``done`` (the
    episode ended within ``max_steps``), ``team_return``, ``length`` and, where the env reports it,
    ``normalized_return``. Pure and jittable; the callers jit it."""
    wrapped = EpisodeStatsWrapper(env)
    info0 = jax.eval_shape(lambda k: wrapped.step(k, wrapped.reset(k)[1], env.sample_actions(k))[-1], keys[0])
    stats = [k for k in ("team_return", "length", "normalized_return") if f"episode_{k}" in info0]

    def episode(key, *args):
        k_reset, k_run = jax.random.split(key)
        obs, state = wrapped.reset(k_reset)

        def body(carry, k_step):
            obs, state, done, out = carry
            k_act, k_env = jax.random.split(k_step)
            obs, state, _, _, _, info = wrapped.step(k_env, state, policy(k_act, obs, *args))
            first = info["episode_done"] & ~done
            out = {k: jnp.where(first, info[f"episode_{k}"], v) for k, v in out.items()}
            return (obs, state, done | info["episode_done"], out), None

        out = {k: jnp.zeros((), info0[f"episode_{k}"].dtype) for k in stats}
        (_, _, done, out), _ = jax.lax.scan(body, (obs, state, jnp.array(False), out),
                                            jax.random.split(k_run, env.max_steps))
        return {"done": done, **out}

    return jax.vmap(episode)(keys, *policy_args)
