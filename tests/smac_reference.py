"""Plain numpy reference of the StarCraft-like combat rules, written from the module docstring of
``envs.smac.env`` (the rules as a contract), not from its JAX code.

Everything is a Python loop in float64: shooters in index order, each shooter's hits one after
another. Only the unit table and the constants of ``envs.smac.units`` are shared with the JAX
implementation (they are data). Arrays follow the environment's layout: allies ``0..N-1``, then
enemies ``N..N+M-1``.
"""
from __future__ import annotations

import math
from typing import Dict, List, Tuple

import numpy as np

from envs.smac import units as U

MAP_SIZE = 32.0
STEP_SECONDS = 8.0 / 22.4
NOOP, STOP, FIRST_MOVE, FIRST_TARGET = 0, 1, 2, 6
#: move actions 2..5: N (+y), S (-y), E (+x), W (-x)
MOVES = ((0.0, 1.0), (0.0, -1.0), (1.0, 0.0), (-1.0, 0.0))


def unit_types(race: str, utype) -> List[U.UnitType]:
    """The ``UnitType`` of every unit."""
    return [U.RACES[race][int(k)] for k in np.asarray(utype)]


def teams(n_all: int, n_units: int) -> List[int]:
    return [0 if u < n_units else 1 for u in range(n_all)]


def centre_dist(pos, a: int, b: int) -> float:
    return math.hypot(float(pos[a][0]) - float(pos[b][0]), float(pos[a][1]) - float(pos[b][1]))


def edge_dist(pos, ty, a: int, b: int) -> float:
    """Edge-to-edge distance of units ``a`` and ``b``."""
    return centre_dist(pos, a, b) - ty[a].radius - ty[b].radius


def raw_hit(shooter: U.UnitType, victim: U.UnitType) -> float:
    """Damage of one hit before shields and armour: damage + bonus when the victim has the attribute."""
    bonus = shooter.bonus if shooter.bonus_vs and getattr(victim, shooter.bonus_vs) else 0.0
    return shooter.damage + bonus


def can_heal(ty, tm, hp, energy, healer: int, v: int) -> bool:
    """Healer ``healer`` may heal ``v`` now (range aside): both alive, same team, ``v`` bio and damaged,
    the healer has energy."""
    return (ty[healer].healer and hp[healer] > 0 and energy[healer] > 0 and hp[v] > 0
            and tm[v] == tm[healer] and ty[v].bio and hp[v] < ty[v].hp)


def substep(race, pos, hp, shield, cooldown, energy, since_damage, utype, target, move, n_units, dt):
    """One sub-step (steps 1-6 of the docstring). Returns ``(pos, hp, shield, cooldown, energy,
    since_damage, enemy damage credit, enemies killed)``."""
    pos = np.array(pos, np.float64)
    hp0 = np.array(hp, np.float64)
    shield0 = np.array(shield, np.float64)
    cooldown = np.array(cooldown, np.float64)
    energy = np.array(energy, np.float64)
    since = np.array(since_damage, np.float64)
    target = [int(x) for x in np.asarray(target)]
    move = np.array(move, np.float64)
    n_all = len(hp0)
    ty = unit_types(race, utype)
    tm = teams(n_all, n_units)
    alive = [hp0[u] > 0 for u in range(n_all)]

    # 1. cooldowns tick down
    cooldown = np.maximum(cooldown - dt, 0.0)

    # 2. orders: valid target, in range (hold), attack or heal
    valid = [False] * n_all
    in_range = [False] * n_all
    for u in range(n_all):
        v = target[u]
        if v < 0 or not alive[u] or not alive[v]:
            continue
        if ty[u].healer and not can_heal(ty, tm, hp0, energy, u, v):
            continue
        valid[u] = True
        in_range[u] = edge_dist(pos, ty, u, v) <= ty[u].range + U.RANGE_SLACK

    fired = [False] * n_all
    hit_list: List[Tuple[int, int]] = []   # (shooter, victim), in shooter order, hits one after another
    for s in range(n_all):
        if not in_range[s] or ty[s].healer or cooldown[s] > 0.0:
            continue
        fired[s] = True
        v = target[s]
        victims = [v]
        if ty[s].splash:
            for w in range(n_all):
                if w != v and alive[w] and tm[w] == tm[v] and edge_dist(pos, ty, w, v) <= U.SPLASH_RADIUS:
                    victims.append(w)
        for w in victims:
            for _ in range(ty[s].hits):
                hit_list.append((s, w))

    heal_in = np.zeros(n_all)
    for u in range(n_all):
        if in_range[u] and ty[u].healer:
            v = target[u]
            amount = min(U.HEAL_RATE * dt, energy[u] / U.ENERGY_PER_HP, ty[v].hp - hp0[v])
            heal_in[v] += amount
            energy[u] -= amount * U.ENERGY_PER_HP

    # 3. hits: shields first, armour on the part that gets through, at least MIN_DAMAGE
    shield = shield0.copy()
    hp_loss = np.zeros(n_all)
    struck = [False] * n_all
    for s, v in hit_list:
        raw = raw_hit(ty[s], ty[v])
        absorbed = min(shield[v], raw)
        shield[v] -= absorbed
        through = raw - absorbed
        if through > 0:
            hp_loss[v] += max(through - ty[v].armour, U.MIN_DAMAGE)
        struck[v] = True

    # 4. damage, deaths (not saved by heals), then heals on the living
    new_hp = np.zeros(n_all)
    died = [False] * n_all
    credit, kills = 0.0, 0
    for u in range(n_all):
        if not alive[u]:
            continue
        after = hp0[u] - hp_loss[u]
        if after <= 0:
            died[u] = True
        else:
            new_hp[u] = min(after + heal_in[u], ty[u].hp)
        if tm[u] == 1:
            credit += (shield0[u] - shield[u]) + min(hp_loss[u], hp0[u])
            kills += int(died[u])
        if new_hp[u] <= 0:
            shield[u] = 0.0

    # 5. movement of the living that do not hold a target in range
    new_pos = pos.copy()
    for u in range(n_all):
        if new_hp[u] <= 0 or in_range[u]:
            continue
        if valid[u]:          # chase, stopping at range
            v = target[u]
            d = centre_dist(pos, u, v)
            step = min(ty[u].speed * dt, edge_dist(pos, ty, u, v) - ty[u].range)
            new_pos[u] = pos[u] + (pos[v] - pos[u]) / d * step
        elif target[u] >= 0:  # invalid target: stand still
            continue
        else:
            new_pos[u] = pos[u] + move[u]
        new_pos[u] = np.clip(new_pos[u], 0.0, MAP_SIZE)

    # 6. shield regeneration, energy regeneration; cooldowns of the attackers reset
    for u in range(n_all):
        since[u] = 0.0 if struck[u] else since[u] + dt
        if new_hp[u] > 0 and since[u] >= U.SHIELD_DELAY:
            shield[u] = min(shield[u] + U.SHIELD_REGEN * dt, ty[u].shield)
        if ty[u].healer and new_hp[u] > 0:
            energy[u] = min(energy[u] + U.ENERGY_REGEN * dt, U.ENERGY_MAX)
        if fired[u]:
            cooldown[u] = ty[u].cooldown
    return new_pos, new_hp, shield, cooldown, energy, since, credit, kills


def avail_actions(race, pos, hp, energy, utype, n_units, n_enemies) -> np.ndarray:
    """``[N, 6 + max(N, M)]`` legal-action mask (the docstring's Actions paragraph)."""
    n_all = n_units + n_enemies
    ty = unit_types(race, utype)
    tm = teams(n_all, n_units)
    out = np.zeros((n_units, FIRST_TARGET + max(n_units, n_enemies)), bool)
    for i in range(n_units):
        if hp[i] <= 0:
            out[i, NOOP] = True
            continue
        out[i, STOP] = True
        for k, (dx, dy) in enumerate(MOVES):
            x = float(pos[i][0]) + dx * ty[i].speed * STEP_SECONDS
            y = float(pos[i][1]) + dy * ty[i].speed * STEP_SECONDS
            out[i, FIRST_MOVE + k] = 0.0 <= x <= MAP_SIZE and 0.0 <= y <= MAP_SIZE
        def reach(v):   # SMAC's shooting range between centres, or the unit's own range edge to edge
            return centre_dist(pos, i, v) <= U.SHOOT_RANGE or edge_dist(pos, ty, i, v) <= ty[i].range + U.RANGE_SLACK

        if ty[i].healer:
            for j in range(n_units):
                out[i, FIRST_TARGET + j] = can_heal(ty, tm, hp, energy, i, j) and reach(j)
        else:
            for j in range(n_enemies):
                out[i, FIRST_TARGET + j] = hp[n_units + j] > 0 and reach(n_units + j)
    return out


def _unit_features(ty, u, hp, shield, cooldown, energy):
    """hp and shield as fractions of their maxima (shield 0 for a type without) and the cooldown as
    a fraction of the weapon's (a medivac: energy / 200)."""
    t = ty[u]
    return (hp[u] / t.hp, shield[u] / t.shield if t.shield > 0 else 0.0,
            energy[u] / U.ENERGY_MAX if t.healer else cooldown[u] / t.cooldown)


def _onehot_type(utype, u):
    return [1.0 if int(utype[u]) == k else 0.0 for k in range(3)]


def observe(race, pos, hp, shield, cooldown, energy, utype, n_units, n_enemies) -> np.ndarray:
    """``[N, obs_dim]`` observations (the docstring's Observation paragraph), one loop per entry."""
    n_all = n_units + n_enemies
    ty = unit_types(race, utype)
    avail = avail_actions(race, pos, hp, energy, utype, n_units, n_enemies)
    out = []
    for i in range(n_units):
        row = []
        if hp[i] <= 0:
            out.append(np.zeros(10 + 10 * n_enemies + 9 * (n_units - 1)))
            continue
        f = lambda u: _unit_features(ty, u, hp, shield, cooldown, energy)
        row += [*f(i), *_onehot_type(utype, i), *[float(a) for a in avail[i, FIRST_MOVE:FIRST_TARGET]]]
        sight = ty[i].sight

        def seen(u, with_attackable):
            dist = centre_dist(pos, i, u)
            if not (hp[u] > 0 and dist <= sight):
                return [0.0] * (10 if with_attackable else 9)
            h, sh, _ = f(u)
            head = [1.0]
            if with_attackable:
                head.append(float(avail[i, FIRST_TARGET + u - n_units] and not ty[i].healer))
            return head + [dist / sight, (float(pos[u][0]) - float(pos[i][0])) / sight,
                           (float(pos[u][1]) - float(pos[i][1])) / sight, h, sh, *_onehot_type(utype, u)]

        for j in range(n_enemies):
            row += seen(n_units + j, True)
        for j in range(n_units):
            if j != i:
                row += seen(j, False)
        out.append(np.array(row))
    return np.array(out)


def global_state(race, pos, hp, shield, cooldown, energy, utype, n_units, n_enemies, last_action, step,
                 max_steps) -> np.ndarray:
    """The critic's input: per unit (allies, then enemies) x / 32, y / 32, hp, shield, cooldown
    fractions, type one-hot, alive; every ally's last action one-hot; the fraction of the episode left."""
    ty = unit_types(race, utype)
    n_actions = FIRST_TARGET + max(n_units, n_enemies)
    out = []
    for u in range(n_units + n_enemies):
        out += [float(pos[u][0]) / MAP_SIZE, float(pos[u][1]) / MAP_SIZE,
                *_unit_features(ty, u, hp, shield, cooldown, energy),
                *_onehot_type(utype, u), float(hp[u] > 0)]
    for i in range(n_units):
        out += [1.0 if int(last_action[i]) == a else 0.0 for a in range(n_actions)]
    out.append(1.0 - step / max_steps)
    return np.array(out)


def orders_from_actions(race, pos, hp, energy, utype, n_units, n_enemies, actions, dt):
    """Agents' actions -> (executed actions [N], target [U], move [U, 2]); illegal = stop, dead = no-op."""
    ty = unit_types(race, utype)
    avail = avail_actions(race, pos, hp, energy, utype, n_units, n_enemies)
    n_all = n_units + n_enemies
    act = np.zeros(n_units, np.int64)
    target = -np.ones(n_all, np.int64)
    move = np.zeros((n_all, 2))
    for i in range(n_units):
        a = int(np.clip(actions[i], 0, avail.shape[1] - 1))
        if hp[i] <= 0:
            act[i] = NOOP
            continue
        act[i] = a if avail[i, a] else STOP
        if act[i] >= FIRST_TARGET:
            j = act[i] - FIRST_TARGET
            target[i] = j if ty[i].healer else n_units + j
        elif act[i] >= FIRST_MOVE:
            move[i] = np.array(MOVES[act[i] - FIRST_MOVE]) * ty[i].speed * dt
    return act, target, move


def toward(pos, u, point, speed_dt):
    """Displacement of ``u`` toward ``point`` by ``speed_dt``, never past it."""
    delta = np.asarray(point, np.float64) - pos[u]
    d = float(np.hypot(*delta))
    if d == 0.0:
        return np.zeros(2)
    return delta / d * min(speed_dt, d)


def scripted_orders(race, pos, hp, energy, utype, n_units, team, dt):
    """The docstring's opponent script for the units of ``team`` (others get -1 / no move)."""
    pos = np.asarray(pos, np.float64)
    n_all = len(hp)
    ty = unit_types(race, utype)
    tm = teams(n_all, n_units)
    target = -np.ones(n_all, np.int64)
    move = np.zeros((n_all, 2))
    foes = [v for v in range(n_all) if tm[v] != team and hp[v] > 0]
    for u in range(n_all):
        if tm[u] != team or hp[u] <= 0:
            continue
        if ty[u].healer:
            best = None
            for v in range(n_all):
                if can_heal(ty, tm, hp, energy, u, v) and edge_dist(pos, ty, u, v) <= ty[u].range + U.RANGE_SLACK:
                    frac = hp[v] / ty[v].hp
                    if best is None or frac < best[0]:
                        best = (frac, v)
            if best is not None:
                target[u] = best[1]
                continue
            army = [v for v in range(n_all) if tm[v] == team and hp[v] > 0 and not ty[v].healer]
            if army:
                centre = pos[army].mean(0)
                if np.hypot(*(centre - pos[u])) > 1.0:
                    move[u] = toward(pos, u, centre, ty[u].speed * dt)
            continue
        if not foes:
            continue
        in_range = [v for v in foes if edge_dist(pos, ty, u, v) <= ty[u].range + U.RANGE_SLACK]
        if in_range:
            target[u] = min(in_range, key=lambda v: (centre_dist(pos, u, v), v))
            continue
        visible = [v for v in foes if centre_dist(pos, u, v) <= ty[u].sight]
        if visible:
            goal = pos[min(visible, key=lambda v: (centre_dist(pos, u, v), v))]
        else:
            goal = pos[foes].mean(0)
        move[u] = toward(pos, u, goal, ty[u].speed * dt)
    return target, move


def enemy_max(race, utype, n_units) -> float:
    """Sum of the enemies' max hp and max shields."""
    return float(sum(t.hp + t.shield for t in unit_types(race, utype)[n_units:]))


def reward(race, utype, n_units, damage_credit, credit, kills, won):
    """Team reward of a step and the new (capped) damage credit."""
    m = len(utype) - n_units
    cap = enemy_max(race, utype, n_units)
    new_credit = min(damage_credit + credit, cap)
    scale = 20.0 / (cap + 10.0 * m + 200.0)
    return (new_credit - damage_credit + 10.0 * kills + 200.0 * float(won)) * scale, new_credit


def step(race, state: Dict[str, np.ndarray], actions, n_units, substeps, scripted_allies=False):
    """One environment step: the agents' orders fixed for the step (or the script for both teams),
    the enemies' script re-decided each sub-step. Returns (state, reward, terminated, won)."""
    s = {k: np.array(v, np.float64) for k, v in state.items()}
    utype = np.asarray(state["utype"])
    n_all = len(utype)
    n_enemies = n_all - n_units
    dt = STEP_SECONDS / substeps
    if not scripted_allies:
        act, a_target, a_move = orders_from_actions(race, s["pos"], s["hp"], s["energy"], utype, n_units,
                                                    n_enemies, actions, dt)
        s["last_action"] = act
        ordered = np.array(a_target)
    credit, kills = 0.0, 0
    for _ in range(substeps):
        if scripted_allies:
            a_target, a_move = scripted_orders(race, s["pos"], s["hp"], s["energy"], utype, n_units, 0, dt)
        else:
            # an attack order whose target died passes to the closest living enemy in range (the
            # script's pick for that unit; -1 when none is in range)
            # (re-chosen every sub-step, the order's own target being dead)
            pick, _ = scripted_orders(race, s["pos"], s["hp"], s["energy"], utype, n_units, 0, dt)
            a_target = ordered.copy()
            for u in range(n_units):
                if ordered[u] >= n_units and s["hp"][ordered[u]] <= 0:
                    a_target[u] = pick[u]
        e_target, e_move = scripted_orders(race, s["pos"], s["hp"], s["energy"], utype, n_units, 1, dt)
        target = np.where(np.arange(n_all) < n_units, a_target, e_target)
        move = np.where((np.arange(n_all) < n_units)[:, None], a_move, e_move)
        (s["pos"], s["hp"], s["shield"], s["cooldown"], s["energy"], s["since_damage"], c, k) = substep(
            race, s["pos"], s["hp"], s["shield"], s["cooldown"], s["energy"], s["since_damage"], utype,
            target, move, n_units, dt)
        credit += c
        kills += k
    allies_dead = not np.any(s["hp"][:n_units] > 0)
    enemies_dead = not np.any(s["hp"][n_units:] > 0)
    won = enemies_dead and not allies_dead
    r, s["damage_credit"] = reward(race, utype, n_units, float(s["damage_credit"]), credit, kills, won)
    s["step"] = s["step"] + 1
    return s, r, allies_dead or enemies_dead, won
