"""Scripted MPE policies, from each agent's own observation only, for pictures and as the
reference points trained returns are read against (``python experiments/mpe_baselines.py``).

Both steer with a PD law ``force = gain * to_target - damping * velocity`` and turn the force into
the environment's action format, with the version's continuous signs (``core.force_to_continuous``)."""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from envs.mpe import core
from envs.mpe.reference import DIM_C, LANDMARK_COLORS, NUM_LANDMARKS, SimpleReference
from envs.mpe.spread import SimpleSpread

Policy = Callable[[jax.Array, jax.Array], jax.Array]  # (key, obs [N, obs_dim]) -> actions


def _discrete_move(force: jax.Array) -> jax.Array:
    """``[N, 2]`` forces -> ``[N]`` moves ``[no_op, left, right, down, up]`` along the larger
    component; idle when the force is nearly zero."""
    axis_x = jnp.abs(force[:, 0]) >= jnp.abs(force[:, 1])
    move = jnp.where(axis_x, jnp.where(force[:, 0] < 0, 1, 2), jnp.where(force[:, 1] < 0, 3, 4))
    return jnp.where(jnp.linalg.norm(force, axis=1) < 0.05, 0, move).astype(jnp.int32)


def spread_greedy_policy(env: SimpleSpread, gain: float = 1.5, damping: float = 0.6) -> Policy:
    """simple_spread: every agent solves the same greedy agent-landmark assignment from its own
    observation (so all agents agree without talking) and steers to its landmark with a PD law.
    Relies on spread's observation layout ``[vel, pos, landmarks - pos, others - pos, comm]``."""
    n = env.num_agents
    version = getattr(env, "version", "v3")

    def assign(rel_landmarks: jax.Array, rel_agents: jax.Array) -> jax.Array:
        # rel_*: positions relative to the observing agent; row 0 of rel_agents is that agent
        d = jnp.linalg.norm(rel_agents[:, None, :] - rel_landmarks[None, :, :], axis=-1)  # [agent, landmark]
        target = jnp.zeros((n,), jnp.int32)
        for _ in range(n):  # n is static: n rounds of "closest free pair wins"
            flat = jnp.argmin(d)
            i, j = flat // n, flat % n
            target = target.at[i].set(j)
            d = d.at[i, :].set(jnp.inf).at[:, j].set(jnp.inf)
        return target[0]

    def policy(key: jax.Array, obs: jax.Array) -> jax.Array:
        del key
        vel = obs[:, 0:2]
        rel_l = obs[:, 4:4 + 2 * n].reshape(n, n, 2)
        rel_o = obs[:, 4 + 2 * n:4 + 2 * n + 2 * (n - 1)].reshape(n, n - 1, 2)
        rel_a = jnp.concatenate([jnp.zeros((n, 1, 2)), rel_o], axis=1)
        goal = jax.vmap(assign)(rel_l, rel_a)
        to_goal = jnp.take_along_axis(rel_l, goal[:, None, None], axis=1)[:, 0]
        force = gain * to_goal - damping * vel
        if env.continuous:
            return core.force_to_continuous(force, version)
        return _discrete_move(force)

    return policy


def reference_talking_policy(env: SimpleReference, gain: float = 8.0, damping: float = 2.0) -> Policy:
    """simple_reference, solved by talking: each agent names (one-hot word = landmark index) the
    landmark whose colour it sees, i.e. its partner's goal, and flies to the landmark its partner
    names; before the first word arrives (step 0) it only brakes. Observation layout
    ``[vel (2), landmarks - pos (6), goal colour (3), partner's word (10)]``."""
    colors = jnp.asarray(LANDMARK_COLORS)
    version = getattr(env, "version", "v3")

    def policy(key: jax.Array, obs: jax.Array) -> jax.Array:
        del key
        vel = obs[:, 0:2]
        rel_l = obs[:, 2:2 + 2 * NUM_LANDMARKS].reshape(-1, NUM_LANDMARKS, 2)
        goal_color = obs[:, 2 + 2 * NUM_LANDMARKS:5 + 2 * NUM_LANDMARKS]
        heard = obs[:, 5 + 2 * NUM_LANDMARKS:5 + 2 * NUM_LANDMARKS + NUM_LANDMARKS]
        say = jnp.argmin(jnp.sum(jnp.square(goal_color[:, None, :] - colors[None]), axis=-1), axis=1)
        target = jnp.argmax(heard, axis=1)
        to_target = jnp.take_along_axis(rel_l, target[:, None, None], axis=1)[:, 0]
        known = jnp.max(heard, axis=1, keepdims=True) > 0.5
        force = jnp.where(known, gain * to_target, 0.0) - damping * vel
        if env.continuous:
            return jnp.concatenate([core.force_to_continuous(force, version),
                                    jax.nn.one_hot(say, DIM_C, dtype=obs.dtype)], axis=1)
        return _discrete_move(force) + 5 * say.astype(jnp.int32)

    return policy
