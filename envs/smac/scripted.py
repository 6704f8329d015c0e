"""Scripted policies of the StarCraft-like battles, in the agents' action space (state-based: they
read the true state, as baselines do, not the observations).

- :func:`random_legal_policy`: uniform over each agent's legal actions;
- :func:`focus_fire_policy`: every attacker shoots the enemy in its range with the least hp +
  shield left (so the team's fire concentrates), else moves toward the closest enemy it sees,
  else toward the living enemies' centre; a medivac heals the most damaged ally in range, else
  follows its army. The built-in opponent shoots the *closest* enemy instead, which spreads its fire.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.smac.env import FIRST_MOVE, FIRST_TARGET, MOVES, STOP, SMACState, StarCraftLike


def random_legal_policy(key: jax.Array, env: StarCraftLike, state: SMACState) -> jax.Array:
    avail = env.avail_actions(state)
    return jax.random.categorical(key, jnp.where(avail, 0.0, -jnp.inf), axis=-1).astype(jnp.int32)


def _move_toward(env: StarCraftLike, state: SMACState, avail: jax.Array, point: jax.Array) -> jax.Array:
    """``[N]`` the legal compass move best aligned with ``point [N, 2] - pos`` (stop if none is)."""
    delta = point - state.pos[:env.n_units]
    score = delta @ jnp.asarray(MOVES).T                                   # [N, 4]
    legal = avail[:, FIRST_MOVE:FIRST_TARGET]
    best = jnp.argmax(jnp.where(legal, score, -jnp.inf), axis=1)
    ok = jnp.take_along_axis(jnp.where(legal, score, -jnp.inf), best[:, None], 1)[:, 0] > 0
    return jnp.where(ok, FIRST_MOVE + best, STOP).astype(jnp.int32)


def focus_fire_policy(key: jax.Array, env: StarCraftLike, state: SMACState) -> jax.Array:
    del key
    n, m = env.n_units, env.n_enemies
    avail = env.avail_actions(state)
    alive = state.hp > 0
    healer = env.of("healer", state)[:n]
    d, _ = env._geometry(state)
    big = jnp.float32(1e9)
    # attackers: the weakest enemy in range
    left = (state.hp + state.shield)[n:]
    can = avail[:, FIRST_TARGET:FIRST_TARGET + m]
    weakest = jnp.argmin(jnp.where(can, left[None], big), axis=1)
    attack = FIRST_TARGET + weakest
    enemy_alive = alive[n:]
    visible = enemy_alive[None] & (d[:n, n:] <= env.of("sight", state)[:n, None])
    closest = jnp.argmin(jnp.where(visible, d[:n, n:], big), axis=1)
    centre = jnp.sum(jnp.where(enemy_alive[:, None], state.pos[n:], 0.0), 0) / jnp.maximum(jnp.sum(enemy_alive), 1)
    goal = jnp.where(jnp.any(visible, axis=1)[:, None], state.pos[n:][closest], centre[None])
    attacker = jnp.where(jnp.any(can, axis=1), attack, _move_toward(env, state, avail, goal))
    army = alive[:n] & ~healer
    army_centre = jnp.sum(jnp.where(army[:, None], state.pos[:n], 0.0), 0) / jnp.maximum(jnp.sum(army), 1)
    # medivacs: the most damaged ally in range, else follow the army
    heal_can = avail[:, FIRST_TARGET:FIRST_TARGET + n]
    frac = state.hp[:n] / env.of("hp", state)[:n]
    neediest = FIRST_TARGET + jnp.argmin(jnp.where(heal_can, frac[None], big), axis=1)
    far = jnp.sqrt(jnp.sum(jnp.square(army_centre[None] - state.pos[:n]), -1)) > 1.0
    follow = jnp.where(far & jnp.any(army), _move_toward(env, state, avail, jnp.broadcast_to(army_centre, (n, 2))),
                       STOP)
    medivac = jnp.where(jnp.any(heal_can, axis=1), neediest, follow)
    act = jnp.where(healer, medivac, attacker)
    return jnp.where(alive[:n], act, 0).astype(jnp.int32)


__all__ = ["random_legal_policy", "focus_fire_policy"]
