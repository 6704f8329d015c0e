"""Copy a live mpe2 environment into our JAX state, to prove the two simulators agree.

mpe2 keeps its world in float64 numpy arrays; the copy is float32 (our dtype) unless asked otherwise. Only
``simple_spread_v3`` and ``simple_reference_v3`` in their standard configuration (no curriculum,
no early termination, full observability) are supported.
"""
from __future__ import annotations

from typing import Any, Union

import jax
import jax.numpy as jnp
import numpy as np

from envs.mpe.reference import LANDMARK_COLORS, ReferenceState, SimpleReference
from envs.mpe.spread import SimpleSpread, SpreadState

_SUPPORTED = ("simple_spread_v3", "simple_reference_v3")


def _task(raw: Any) -> str:
    """Which supported task ``raw`` is. By class, not ``metadata["name"]``: mpe2 writes that name
    into the ``metadata`` dict shared by all its envs, so it names the most recently built task."""
    from mpe2.simple_reference import simple_reference
    from mpe2.simple_spread import simple_spread

    if isinstance(raw, simple_spread.raw_env):
        return "simple_spread_v3"
    if isinstance(raw, simple_reference.raw_env):
        return "simple_reference_v3"
    raise ValueError(f"from_pettingzoo: expected an mpe2 {' or '.join(_SUPPORTED)} env; got {type(raw).__module__}."
                     f"{type(raw).__name__}")


def _raw(pz_env: Any) -> Any:
    raw = getattr(pz_env, "unwrapped", pz_env)
    name = _task(raw)
    if getattr(raw.world.agents[0].state, "_p_pos", None) is None:
        raise ValueError("from_pettingzoo: the mpe2 env has no state yet; call pz_env.reset(seed=...) first")
    if name == "simple_spread_v3":
        sc = raw.scenario
        if sc.curriculum or sc.terminate_on_success or sc.num_agent_neighbors is not None \
                or sc.num_landmark_neighbors is not None:
            raise ValueError("from_pettingzoo: only the standard simple_spread_v3 is supported "
                             "(curriculum=False, terminate_on_success=False, num_*_neighbors=None)")
    return raw


def _stack(rows, dtype) -> jnp.ndarray:
    return jnp.asarray(np.stack([np.asarray(r, np.float64) for r in rows]).astype(dtype))


def env_like(pz_env: Any) -> Union[SimpleSpread, SimpleReference]:
    """Our environment configured like ``pz_env`` (agent count, action type, local_ratio, episode length)."""
    raw = _raw(pz_env)
    kw = dict(continuous=bool(raw.continuous_actions), local_ratio=float(raw.local_ratio),
              max_steps=int(raw.max_cycles))
    if _task(raw) == "simple_spread_v3":
        return SimpleSpread(num_agents=len(raw.world.agents), **kw)
    return SimpleReference(**kw)


def from_pettingzoo(pz_env: Any, dtype=np.float32) -> Union[SpreadState, ReferenceState]:
    """Our state equal to the current state of an mpe2 spread/reference env (parallel or AEC).

    Reads, in mpe2's entity order (agents then landmarks), positions, velocities, the agents'
    communication states, the step counter and, for reference, each agent's goal landmark.
    ``dtype=np.float64`` (inside ``jax.enable_x64(True)``) keeps mpe2's precision, so that our
    step can be checked as the very same function as mpe2's."""
    if np.dtype(dtype) == np.float64 and not jax.config.jax_enable_x64:
        raise ValueError("from_pettingzoo: dtype=float64 needs jax x64; wrap the call in `with jax.enable_x64(True):`")
    raw = _raw(pz_env)
    world = raw.world
    entities = list(world.agents) + list(world.landmarks)
    p_pos = _stack([e.state.p_pos for e in entities], dtype)
    p_vel = _stack([e.state.p_vel for e in entities], dtype)
    c = _stack([a.state.c for a in world.agents], dtype)
    step = jnp.asarray(raw.steps, jnp.int32)
    if _task(raw) == "simple_spread_v3":
        return SpreadState(p_pos=p_pos, p_vel=p_vel, c=c, step=step)
    landmarks = list(world.landmarks)
    colors = np.stack([lm.color for lm in landmarks])
    if not np.allclose(colors, LANDMARK_COLORS):
        raise ValueError(f"from_pettingzoo: unexpected landmark colours {colors.tolist()}; "
                         f"this port assumes mpe2's fixed {LANDMARK_COLORS.tolist()}")
    for i, agent in enumerate(world.agents):
        if agent.goal_a is not world.agents[1 - i]:
            raise ValueError("from_pettingzoo: expected each agent's goal_a to be the other agent")
    goal = jnp.asarray([landmarks.index(a.goal_b) for a in world.agents], jnp.int32)
    return ReferenceState(p_pos=p_pos, p_vel=p_vel, c=c, goal=goal, step=step)
