"""``memory_cue``: the smallest task that needs a memory.

At an episode's first step every agent sees the same cue, one of ``cues`` values (one-hot); at every
later step the cue entries are zero. An episode lasts ``length`` steps and only the last one is
rewarded: each agent gets 1 if its (discrete) action there equals the cue, else 0. Observations are
``[cue one-hot (cues), first-step flag, last-step flag]``.

A feed-forward policy sees the same observation at the last step whatever the cue was, so its
expected episode return is at most ``1 / cues`` per agent (chance); a policy that remembers the
first observation reaches 1. Used to check that recurrent networks carry their state.
"""
from __future__ import annotations

from typing import Tuple

import flax.struct
import jax
import jax.numpy as jnp

from envs.core import MultiAgentEnv


@flax.struct.dataclass
class MemoryCueState:
    cue: jax.Array    # int32 scalar
    step: jax.Array   # int32 scalar: steps taken in this episode


class MemoryCue(MultiAgentEnv):
    def __init__(self, num_agents: int = 2, cues: int = 2, length: int = 4):
        for key, value, low in (("num_agents", num_agents, 1), ("cues", cues, 2), ("length", length, 2)):
            if not isinstance(value, int) or value < low:
                raise ValueError(f"memory_cue: {key} must be an integer >= {low}; got {value!r}")
        self.name = "memory_cue"
        self.num_agents, self.cues, self.length = num_agents, cues, length
        self.continuous = False
        self.max_steps = length
        self.obs_dims = (cues + 2,) * num_agents
        self.action_dims = (cues,) * num_agents
        self.agent_names = tuple(f"agent_{i}" for i in range(num_agents))

    def reset(self, key: jax.Array) -> Tuple[jax.Array, MemoryCueState]:
        state = MemoryCueState(cue=jax.random.randint(key, (), 0, self.cues, jnp.int32), step=jnp.zeros((), jnp.int32))
        return self.observe(state), state

    def step(self, key: jax.Array, state: MemoryCueState, actions: jax.Array):
        del key
        actions = self.check_actions(actions)
        last = state.step == self.length - 1
        reward = jnp.where(last, (actions == state.cue).astype(jnp.float32), 0.0)
        state = state.replace(step=state.step + 1)
        done = jnp.full((self.num_agents,), state.step >= self.length)
        return self.observe(state), state, reward, done, jnp.zeros_like(done), {}

    def observe(self, state: MemoryCueState) -> jax.Array:
        first = state.step == 0
        cue = jax.nn.one_hot(state.cue, self.cues) * first
        flags = jnp.stack([first, state.step == self.length - 1]).astype(jnp.float32)
        return jnp.broadcast_to(jnp.concatenate([cue, flags]), (self.num_agents, self.cues + 2))

    def draw(self, ax, state: MemoryCueState) -> None:
        """One matplotlib frame (used by envs.render): the step, and the cue while it is shown."""
        step, cue = int(state.step), int(state.cue)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1)
        ax.axis("off")
        shown = f"cue {cue} (shown now)" if step == 0 else "cue hidden"
        ax.text(0.5, 0.6, shown, ha="center", va="center", fontsize=14)
        ax.text(0.5, 0.35, f"step {step} of {self.length}" + (" (rewarded)" if step == self.length else ""),
                ha="center", va="center", fontsize=11)
