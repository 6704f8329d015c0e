"""Expose any pemjax environment as a PettingZoo ``ParallelEnv`` (dicts keyed by agent name).

The adapter is for interop and API testing, not speed: it steps one environment at a time from
Python. Observations and actions are unpadded per agent (each agent's own ``obs_dims[i]`` /
``action_dims[i]``); agents leave ``env.agents`` once their episode has ended, and the caller
resets (wrap the env without :class:`envs.wrappers.AutoResetWrapper`). An environment with per-step
legal actions (``avail_actions``) reports them in PettingZoo's convention: ``infos[agent]
["action_mask"]``, an int8 vector over the agent's actions (1 = legal), after every reset and step.
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from pettingzoo.utils.env import ParallelEnv

from envs.core import MultiAgentEnv

RENDER_MODES = ("rgb_array", "human")
#: pyplot backends that cannot open a window
_NON_INTERACTIVE = ("agg", "cairo", "pdf", "pgf", "ps", "svg", "template")


def _contains_autoreset(env: MultiAgentEnv) -> bool:
    from envs.wrappers import AutoResetWrapper, Wrapper
    while isinstance(env, Wrapper):
        if isinstance(env, AutoResetWrapper):
            return True
        env = env._env
    return False


class PemjaxParallelEnv(ParallelEnv):
    """PettingZoo view of one pemjax environment. Build it with :func:`to_pettingzoo`."""

    def __init__(self, env: MultiAgentEnv, seed: Optional[int] = None, render_mode: Optional[str] = None):
        if not isinstance(env, MultiAgentEnv):
            raise TypeError(f"to_pettingzoo expects a envs.MultiAgentEnv; got {type(env).__name__} "
                            f"(build one with envs.make(name))")
        if _contains_autoreset(env):
            raise ValueError("to_pettingzoo: pass the env without AutoResetWrapper; PettingZoo callers reset "
                             "themselves when all agents are done")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"to_pettingzoo: render_mode must be one of {RENDER_MODES} or None; got {render_mode!r}")
        names = tuple(env.agent_names) or tuple(f"agent_{i}" for i in range(env.num_agents))
        if len(names) != env.num_agents or len(set(names)) != len(names):
            raise ValueError(f"{env.name}: agent_names must be {env.num_agents} distinct names; got {names}")

        self.env = env
        self.render_mode = render_mode
        self._window = None   # human mode: (figure, image) of the window, opened on the first render()
        if render_mode == "human":
            import matplotlib
            backend = matplotlib.get_backend().lower()
            if backend in _NON_INTERACTIVE:
                gymnasium.logger.warn(
                    f"render_mode='human': matplotlib's backend {backend!r} cannot open a window (no display?); "
                    f"frames are drawn but not shown. Use render_mode='rgb_array', or an interactive backend "
                    f"(MPLBACKEND=TkAgg) on a machine with a display")
        self.metadata = {"name": f"pemjax_{env.name}", "render_modes": list(RENDER_MODES),
                         "is_parallelizable": True}
        self.possible_agents = list(names)
        self.agents: list = []
        self._index = {a: i for i, a in enumerate(names)}
        self.observation_spaces = {
            a: gymnasium.spaces.Box(-np.inf, np.inf, (env.obs_dims[i],), np.float32) for a, i in self._index.items()}
        if env.continuous:
            self.action_spaces = {
                a: gymnasium.spaces.Box(np.float32(env.action_low), np.float32(env.action_high),
                                        (env.action_dims[i],), np.float32) for a, i in self._index.items()}
        else:
            self.action_spaces = {a: gymnasium.spaces.Discrete(env.action_dims[i]) for a, i in self._index.items()}
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (env.global_state_dim,), np.float32)

        # One compiled function each; the PRNG key is advanced inside so a step is one dispatch.
        def _reset(key):
            key, sub = jax.random.split(key)
            return key, env.reset(sub)

        def _step(key, state, actions):
            key, sub = jax.random.split(key)
            return key, env.step(sub, state, actions)

        self._reset_fn = jax.jit(_reset)
        self._step_fn = jax.jit(_step)
        self._global_state_fn = jax.jit(env.global_state)
        self._avail_fn = jax.jit(env.avail_actions) if hasattr(env, "avail_actions") else None
        seed = int(np.random.SeedSequence().generate_state(1)[0]) if seed is None else int(seed)
        self._key = jax.random.PRNGKey(seed)
        self._state: Any = None
        self._done = np.zeros(env.num_agents, bool)

    # ---- spaces ---------------------------------------------------------------------------------
    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        return self.action_spaces[agent]

    # ---- conversions -----------------------------------------------------------------------------
    def _obs_dict(self, obs: np.ndarray, agents) -> Dict[str, np.ndarray]:
        return {a: np.asarray(obs[self._index[a], :self.env.obs_dims[self._index[a]]], np.float32) for a in agents}

    def _info_dict(self, info: Dict[str, Any], agents) -> Dict[str, Dict[str, Any]]:
        # ``[N, ...]`` entries are per agent; anything else is shared by all agents.
        n = self.env.num_agents
        out = {a: {} for a in agents}
        if self._avail_fn is not None:
            avail = np.asarray(self._avail_fn(self._state))
            for a in agents:
                i = self._index[a]
                out[a]["action_mask"] = avail[i, :self.env.action_dims[i]].astype(np.int8)
        for k, v in info.items():
            v = np.asarray(v)
            for a in agents:
                out[a][k] = v[self._index[a]] if v.ndim >= 1 and v.shape[0] == n else v
        return out

    def _actions_array(self, actions: Dict[str, Any]) -> jax.Array:
        unknown = set(actions) - set(self.possible_agents)
        if unknown:
            raise ValueError(f"{self.env.name}: unknown agent(s) {sorted(unknown)} in actions; "
                             f"agents are {self.possible_agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"{self.env.name}: no action for live agent(s) {missing}; pass one per agent in env.agents")
        env = self.env
        if env.continuous:
            arr = np.zeros((env.num_agents, env.action_dim), np.float32)
            for a in self.agents:
                i = self._index[a]
                v = np.asarray(actions[a], np.float32).reshape(-1)
                if v.shape != (env.action_dims[i],):
                    raise ValueError(f"{env.name}: action of {a} must have shape ({env.action_dims[i]},); "
                                     f"got {np.shape(actions[a])}")
                arr[i, :v.shape[0]] = v
        else:
            arr = np.zeros((env.num_agents,), np.int32)
            for a in self.agents:
                v = np.asarray(actions[a])
                if v.size != 1 or not np.issubdtype(v.dtype, np.integer):
                    raise ValueError(f"{env.name}: action of {a} must be one integer in "
                                     f"[0, {env.action_dims[self._index[a]]}); got {actions[a]!r}")
                arr[self._index[a]] = int(v.reshape(()))
        return jnp.asarray(arr)

    # ---- the ParallelEnv API -----------------------------------------------------------------------
    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None) -> Tuple[dict, dict]:
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._key, (obs, self._state) = self._reset_fn(self._key)
        self.agents = list(self.possible_agents)
        self._done = np.zeros(self.env.num_agents, bool)
        return self._obs_dict(np.asarray(obs), self.agents), self._info_dict({}, self.agents)

    def step(self, actions: Dict[str, Any]):
        if self._state is None or not self.agents:
            raise RuntimeError(f"{self.env.name}: step() called with no live agents; call reset() first")
        live = list(self.agents)
        self._key, out = self._step_fn(self._key, self._state, self._actions_array(actions))
        obs, self._state, reward, terminated, truncated, info = out
        obs, reward, terminated, truncated, info = jax.device_get((obs, reward, terminated, truncated, info))
        idx = [self._index[a] for a in live]
        rewards = {a: float(reward[i]) for a, i in zip(live, idx)}
        terms = {a: bool(terminated[i]) for a, i in zip(live, idx)}
        truncs = {a: bool(truncated[i]) for a, i in zip(live, idx)}
        self._done |= np.asarray(terminated, bool) | np.asarray(truncated, bool)
        self.agents = [a for a in live if not self._done[self._index[a]]]
        return self._obs_dict(obs, live), rewards, terms, truncs, self._info_dict(info, live)

    def state(self) -> np.ndarray:
        if self._state is None:
            raise RuntimeError(f"{self.env.name}: state() called before reset()")
        return np.asarray(self._global_state_fn(self._state), np.float32)

    def render(self) -> Optional[np.ndarray]:
        """``rgb_array``: the frame ``[H, W, 3]`` uint8; ``human``: the frame shown in a matplotlib
        window (updated in place), returns None."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self._state is None:
            raise RuntimeError(f"{self.env.name}: render() called before reset()")
        from envs.render import render_frame
        frame = render_frame(self.env, self._state)
        if self.render_mode == "rgb_array":
            return frame
        import matplotlib.pyplot as plt
        if self._window is None:
            fig, ax = plt.subplots(num=f"pemjax {self.env.name}")
            ax.set_axis_off()
            self._window = (fig, ax.imshow(frame))
        else:
            self._window[1].set_data(frame)
        fig = self._window[0]
        fig.canvas.draw_idle()
        if matplotlib_interactive():
            plt.pause(0.001)
        return None

    def close(self) -> None:
        if self._window is not None:
            import matplotlib.pyplot as plt
            plt.close(self._window[0])
            self._window = None
        self._state = None
        self.agents = []


def matplotlib_interactive() -> bool:
    import matplotlib
    return matplotlib.get_backend().lower() not in _NON_INTERACTIVE


def to_pettingzoo(env: MultiAgentEnv, seed: Optional[int] = None,
                  render_mode: Optional[str] = None) -> PemjaxParallelEnv:
    """Wrap ``env`` as a PettingZoo ``ParallelEnv``; ``seed`` seeds the key chain used until
    ``reset(seed=...)`` reseeds it; ``render_mode`` may be ``"rgb_array"`` (frames returned) or
    ``"human"`` (a matplotlib window; where no window can open, a warning says so)."""
    return PemjaxParallelEnv(env, seed=seed, render_mode=render_mode)


__all__ = ["PemjaxParallelEnv", "to_pettingzoo"]
