"""A hand-written SAR policy that reads only the observations (a baseline and a test oracle).

Scouts sweep: each heads for the coverage cell with the lowest seen fraction, preferring near
cells, with a fixed per-scout preference so that scouts spread instead of flocking. Rescuers fly
to the nearest detected, unrescued victim and winch once within reach; with nothing to rescue
they drift toward the arena centre, where detections are likely to be close.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.sar.env import WINCH_ACTION, SearchAndRescue

Policy = Callable[[jax.Array, jax.Array], jax.Array]


def scripted_policy(env: SearchAndRescue, kp: float = 4.0, kd: float = 2.0, k_sep: float = 4.0) -> Policy:
    s, r, n, v, g = env.n_scouts, env.n_rescuers, env.num_agents, env.n_victims, env.coverage_grid
    vic0 = 7 + 2 * (n - 1)
    cov0 = vic0 + 4 * v
    a = env.arena
    centres = ((np.arange(g) + 0.5) / g * 2 * a - a).astype(np.float32)
    cx, cy = np.meshgrid(centres, centres)
    cells = jnp.asarray(np.stack([cx.ravel(), cy.ravel()], -1))                  # [G*G, 2]
    prefer = jnp.asarray(np.random.default_rng(0).uniform(0, 0.5, (s, g * g)), jnp.float32)
    reach = 0.75 * env.rescue_radius
    spacing = 1.5 * (2 * float(np.max(env.radius)))

    def scout_goals(obs: jax.Array) -> jax.Array:
        pos, seen = obs[:, 0:2], obs[:, cov0:cov0 + g * g]
        d = jnp.linalg.norm(cells[None] - pos[:, None], axis=-1) / a
        return cells[jnp.argmin(2.0 * seen + 0.3 * d + prefer, axis=1)] - pos      # [S, 2] relative

    def rescuer_goals(obs: jax.Array):
        slots = obs[:, vic0:vic0 + 5 * v].reshape(r, v, 5)
        rel, det, res = slots[..., 0:2], slots[..., 2], slots[..., 3]
        own = jnp.linalg.norm(rel, axis=-1)                                       # [R, V]
        # other rescuers' distances to each victim, from the same observation
        mates = obs[:, 7 + 2 * s:vic0].reshape(r, r - 1, 2)  # others: scouts, then the other rescuers
        theirs = jnp.min(jnp.linalg.norm(rel[:, None] - mates[:, :, None], axis=-1), axis=1, initial=jnp.inf)
        # a victim another rescuer is closer to is left to it (unless nothing else is open)
        d = jnp.where((det > 0.5) & (res < 0.5), own + jnp.where(theirs < own, 10.0 * a, 0.0), jnp.inf)
        k = jnp.argmin(d, axis=1)
        have = jnp.isfinite(jnp.min(d, axis=1))
        goal = jnp.where(have[:, None], jnp.take_along_axis(rel, k[:, None, None], 1)[:, 0], -obs[:, 0:2])
        return goal, have & (jnp.take_along_axis(own, k[:, None], 1)[:, 0] < reach)

    def separation(obs: jax.Array) -> jax.Array:
        """Push away from UAVs closer than ``spacing`` (collisions cost the team)."""
        rel = obs[:, 7:vic0].reshape(n, n - 1, 2)
        d = jnp.linalg.norm(rel, axis=-1, keepdims=True)
        w = jnp.clip((spacing - d) / spacing, 0.0, 1.0)
        return -jnp.sum(w * rel / jnp.maximum(d, 1e-6), axis=1)

    def policy(key: jax.Array, obs: jax.Array) -> jax.Array:
        del key
        rel_s = scout_goals(obs[:s])
        rel_r, winch = rescuer_goals(obs[s:, :env.rescuer_obs_dim])
        rel = jnp.concatenate([rel_s, rel_r], 0)
        vel = obs[:, 2:4]
        push = separation(obs)
        if env.continuous:
            u = jnp.clip(kp * rel - kd * vel + k_sep * push, -1.0, 1.0)
            # at the victim: brake and winch
            u = u.at[s:].set(jnp.where(winch[:, None], jnp.clip(-kd * vel[s:], -1, 1), u[s:]))
            w = jnp.where(winch, 1.0, -1.0)
            third = jnp.concatenate([jnp.zeros((s,)), w])[:, None]
            return jnp.concatenate([u, third], 1)
        rel = rel + k_sep / kp * push
        axis_x = jnp.abs(rel[:, 0]) >= jnp.abs(rel[:, 1])
        move = jnp.where(axis_x, jnp.where(rel[:, 0] < 0, 1, 2), jnp.where(rel[:, 1] < 0, 3, 4))
        return move.at[s:].set(jnp.where(winch, WINCH_ACTION, move[s:])).astype(jnp.int32)

    return policy
