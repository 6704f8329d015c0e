"""StarCraft-like combat rules, observations and critic state (envs/smac/env.py, module docstring)
against the numpy reference in
tests/smac_reference.py, on hand-built situations.

Every situation runs the JAX ``_substep`` / ``avail_actions`` / ``step`` and the reference and
compares them; most also pin the hand-computed numbers, so that the reference itself is checked.
Unit type indices: protoss 0 stalker, 1 zealot, 2 colossus; terran 0 marine, 1 marauder, 2 medivac.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.smac import SMACState
from tests import smac_reference as R

STALKER, ZEALOT, COLOSSUS = 0, 1, 2
MARINE, MARAUDER, MEDIVAC = 0, 1, 2
TOL = dict(rtol=1e-5, atol=1e-5)

# small battles keep the situations readable: allies 0..N-1, enemies N..
P = envs.make("protoss_5v5", n_units=2, n_enemies=5)     # units 0, 1 | 2..6
T = envs.make("terran_5v5", n_units=3, n_enemies=2)      # units 0, 1, 2 | 3, 4
P5, T5 = envs.make("protoss_5v5"), envs.make("terran_5v5")

_JIT: dict = {}


def jitted(env, name):
    """``jax.jit`` of ``env.<name>``, compiled once per environment."""
    key = (id(env), name)
    if key not in _JIT:
        _JIT[key] = jax.jit(getattr(env, name))
    return _JIT[key]


def build(env, utype, pos=None, hp=None, shield=None, cooldown=None, energy=None, since=None,
          damage_credit=0.0, step=0):
    """An ``SMACState`` with full hp / shields, cooldown 0, medivacs at 50 energy unless given; units
    not placed by ``pos`` (dict index -> (x, y)) stand far apart."""
    u = env.n_all
    utype = np.asarray(utype, np.int32)
    ty = R.unit_types(env.race, utype)
    xy = np.array([(2.0 + 4 * k, 30.0) for k in range(env.n_units)]
                  + [(30.0 - 4 * k, 2.0) for k in range(env.n_enemies)], np.float32)
    for k, v in (pos or {}).items():
        xy[k] = v

    def full(values, default):
        out = np.array(default, np.float32)
        for k, v in (values or {}).items():
            out[k] = v
        return jnp.asarray(out)

    return SMACState(
        pos=jnp.asarray(xy), hp=full(hp, [t.hp for t in ty]), shield=full(shield, [t.shield for t in ty]),
        cooldown=full(cooldown, np.zeros(u)), energy=full(energy, [50.0 if t.healer else 0.0 for t in ty]),
        since_damage=full(since, np.zeros(u)), utype=jnp.asarray(utype),
        last_action=jnp.zeros((env.n_units,), jnp.int32), damage_credit=jnp.float32(damage_credit),
        step=jnp.int32(step))


def orders(env, target=None, move=None):
    """``target [U]`` (-1 unless given as dict index -> unit) and ``move [U, 2]``."""
    t = np.full(env.n_all, -1, np.int32)
    m = np.zeros((env.n_all, 2), np.float32)
    for k, v in (target or {}).items():
        t[k] = v
    for k, v in (move or {}).items():
        m[k] = v
    return t, m


def ref_substep(env, s: SMACState, target, move):
    a = lambda x: np.asarray(x)
    return R.substep(env.race, a(s.pos), a(s.hp), a(s.shield), a(s.cooldown), a(s.energy), a(s.since_damage),
                     a(s.utype), target, move, env.n_units, env.dt)


def substep(env, s: SMACState, target=None, move=None):
    """One JAX sub-step and one reference sub-step from ``s``; asserts they agree, returns the JAX
    state, credit and kills."""
    t, m = orders(env, target, move)
    out, credit, kills = jitted(env, "_substep")(s, jnp.asarray(t), jnp.asarray(m))
    pos, hp, shield, cooldown, energy, since, r_credit, r_kills = ref_substep(env, s, t, m)
    np.testing.assert_allclose(np.asarray(out.pos), pos, **TOL, err_msg="pos")
    np.testing.assert_allclose(np.asarray(out.hp), hp, **TOL, err_msg="hp")
    np.testing.assert_array_equal(np.asarray(out.hp) > 0, hp > 0, err_msg="alive")
    live = hp > 0   # the state of a dead unit beyond hp 0 is not part of the rules
    for name, got, want in (("shield", out.shield, shield), ("cooldown", out.cooldown, cooldown),
                            ("energy", out.energy, energy), ("since_damage", out.since_damage, since)):
        np.testing.assert_allclose(np.asarray(got)[live], want[live], **TOL, err_msg=name)
    assert np.all(np.asarray(out.shield)[~live] == 0.0)
    np.testing.assert_allclose(float(credit), r_credit, **TOL, err_msg="credit")
    assert int(kills) == r_kills
    return out, float(credit), int(kills)


def as_dict(s: SMACState):
    return {k: np.asarray(getattr(s, k)) for k in ("pos", "hp", "shield", "cooldown", "energy", "since_damage",
                                                  "utype", "last_action", "damage_credit", "step")}


def step_both(env, s: SMACState, actions, name="step"):
    """One JAX ``env.step`` (or ``mirror_step``) and one reference step; asserts they agree."""
    key = jax.random.PRNGKey(1)
    if name == "step":
        _, out, reward, term, trunc, info = jitted(env, "step")(key, s, jnp.asarray(actions, jnp.int32))
    else:
        _, out, reward, term, trunc, info = jitted(env, "mirror_step")(key, s)
    ref, r_reward, r_term, r_won = R.step(env.race, as_dict(s), actions, env.n_units, env.substeps,
                                          scripted_allies=name != "step")
    live = ref["hp"] > 0
    for k in ("pos", "hp", "damage_credit", "step", "last_action"):
        np.testing.assert_allclose(np.asarray(getattr(out, k)), ref[k], **TOL, err_msg=k)
    for k in ("shield", "cooldown", "energy", "since_damage"):
        np.testing.assert_allclose(np.asarray(getattr(out, k))[live], ref[k][live], **TOL, err_msg=k)
    np.testing.assert_allclose(np.asarray(reward), np.full(env.n_units, r_reward), **TOL, err_msg="reward")
    assert bool(term[0]) == r_term and bool(info["won"]) == r_won
    return out, float(reward[0]), bool(term[0]), bool(info["won"])


def avail_both(env, s: SMACState):
    got = np.asarray(jitted(env, "avail_actions")(s))
    want = R.avail_actions(env.race, np.asarray(s.pos), np.asarray(s.hp), np.asarray(s.energy),
                           np.asarray(s.utype), env.n_units, env.n_enemies)
    np.testing.assert_array_equal(got, want)
    return got


# ---- damage, armour, bonus, shields -----------------------------------------------------------------
def test_marine_vs_marine_no_armour_simultaneous_fire():
    """Two marines in range shoot each other in the same sub-step: 6 each, no armour."""
    s = build(T, [MARINE, MARINE, MARINE, MARINE, MARINE], pos={0: (10, 10), 3: (14, 10)})
    out, credit, kills = substep(T, s, target={0: 3, 3: 0})
    assert float(out.hp[3]) == 39.0 and float(out.hp[0]) == 39.0
    assert credit == 6.0 and kills == 0
    np.testing.assert_allclose(np.asarray(out.cooldown)[[0, 3]], [0.61, 0.61], **TOL)
    assert float(out.since_damage[3]) == 0.0
    np.testing.assert_allclose(float(out.since_damage[1]), T.dt, **TOL)
    np.testing.assert_array_equal(np.asarray(out.pos), np.asarray(s.pos))   # holders stay


def test_marauder_bonus_vs_armoured_and_armour():
    """Marauder on marauder 10 + 10 - 1 = 19; marauder on marine 10; marine on marauder 6 - 1 = 5."""
    s = build(T, [MARAUDER, MARAUDER, MARINE, MARAUDER, MARINE],
              pos={0: (10, 10), 1: (10, 12), 2: (11, 11), 3: (14, 10), 4: (14, 12)})
    out, credit, _ = substep(T, s, target={0: 3, 1: 4, 2: 3})
    assert float(out.hp[3]) == 125.0 - 19.0 - 5.0 and float(out.hp[4]) == 45.0 - 10.0
    assert credit == 34.0


def test_stalker_on_shields_armour_not_applied():
    """Shields take the whole hit (13 on a zealot, 13 + 5 on a stalker); hp untouched."""
    s = build(P, [STALKER, STALKER, ZEALOT, STALKER, ZEALOT, ZEALOT, ZEALOT], pos={0: (10, 10), 1: (10, 14),
                                                                                  2: (14, 10), 3: (14, 14)})
    out, credit, _ = substep(P, s, target={0: 2, 1: 3})
    assert float(out.shield[2]) == 37.0 and float(out.hp[2]) == 100.0
    assert float(out.shield[3]) == 62.0 and float(out.hp[3]) == 80.0
    assert credit == 31.0


@pytest.mark.parametrize("shield, hp_after, shield_after", [
    (5.0, 93.0, 0.0),      # zealot: 5 absorbed, 8 - armour 1 = 7 to hp
    (12.8, 99.5, 0.0),     # 0.2 through: at least 0.5
    (13.0, 100.0, 0.0),    # absorbed whole: no hp damage
    (0.0, 88.0, 0.0),      # no shield: 13 - 1
])
def test_partial_shield_breakthrough(shield, hp_after, shield_after):
    """A hit that partly breaks through: armour on the part that gets through, min 0.5."""
    s = build(P, [STALKER, STALKER, ZEALOT, ZEALOT, ZEALOT, ZEALOT, ZEALOT], pos={0: (10, 10), 2: (14, 10)},
              shield={2: shield})
    out, credit, _ = substep(P, s, target={0: 2})
    np.testing.assert_allclose([float(out.hp[2]), float(out.shield[2])], [hp_after, shield_after], **TOL)
    np.testing.assert_allclose(credit, shield + 100.0 - hp_after, **TOL)


def test_zealot_two_hits():
    """Zealot: 2 hits of 8 (melee, range 0.1): 16 off shields; a shield of 10 absorbs the first hit and
    2 of the second (6 - 1 = 5 to hp); without shields 7 + 7."""
    s = build(P, [ZEALOT, ZEALOT, ZEALOT, STALKER, ZEALOT, ZEALOT, ZEALOT],
              pos={0: (10, 10), 2: (11.05, 10), 1: (10, 16), 3: (11.175, 16)}, shield={3: 10.0})
    out, _, _ = substep(P, s, target={0: 2, 1: 3})
    assert float(out.shield[2]) == 34.0 and float(out.hp[2]) == 100.0
    assert float(out.shield[3]) == 0.0 and float(out.hp[3]) == 75.0
    s = build(P, [ZEALOT, ZEALOT, ZEALOT, ZEALOT, ZEALOT, ZEALOT, ZEALOT], pos={0: (10, 10), 2: (11.05, 10)},
              shield={2: 0.0})
    out, _, _ = substep(P, s, target={0: 2})
    assert float(out.hp[2]) == 86.0


@pytest.mark.parametrize("first, second, hp_after", [(ZEALOT, STALKER, 58.0), (STALKER, ZEALOT, 59.0)])
def test_two_shooters_one_target_in_index_order(first, second, hp_after):
    """Shooter 0's hits land before shooter 1's: an enemy stalker with 10 shield loses 5 + 17 when
    the zealot fires first, 7 + 7 + 7 when the stalker does."""
    where = {ZEALOT: (14.825, 16.0), STALKER: (16.0, 20.0)}
    s = build(P, [first, second, STALKER, ZEALOT, ZEALOT, ZEALOT, ZEALOT],
              pos={0: where[first], 1: where[second], 2: (16.0, 16.0)}, shield={2: 10.0})
    out, credit, _ = substep(P, s, target={0: 2, 1: 2})
    assert float(out.hp[2]) == hp_after and float(out.shield[2]) == 0.0
    assert credit == 10.0 + 80.0 - hp_after


def test_colossus_splash():
    """Colossus (2 x 10, +5 light) on a zealot splashes the living enemies whose edge is within 0.5 of
    the target's edge: a zealot at 0.4 and a stalker at 0.45 are hit; a stalker at 0.6, a dead zealot
    and an ally inside the zone are not."""
    c = (15.0, 16.0)
    s = build(P, [COLOSSUS, STALKER, ZEALOT, ZEALOT, STALKER, STALKER, ZEALOT],
              pos={0: (10.0, 16.0), 1: (15.0 + 1.2, 16.0), 2: c, 3: (15.0, 16.0 + 1.4),
                   4: (15.0 - 0.5 - 0.625 - 0.45, 16.0), 5: (15.0, 16.0 - 0.5 - 0.625 - 0.6), 6: (15.9, 16.0)},
              hp={6: 0.0}, since={1: 5.0, 5: 5.0})
    out, credit, _ = substep(P, s, target={0: 2})
    np.testing.assert_allclose(np.asarray(out.shield), [150, 80, 20, 20, 60, 80, 0], **TOL)
    np.testing.assert_allclose(np.asarray(out.hp), [200, 80, 100, 100, 80, 80, 0], **TOL)
    assert credit == 80.0
    np.testing.assert_allclose(np.asarray(out.since_damage)[[1, 2, 3, 4, 5]], [5 + P.dt, 0, 0, 0, 5 + P.dt], **TOL)


def test_colossus_splash_breaks_shields_then_armour():
    """Splash hits go through shields and armour like the primary ones: shieldless zealots take
    2 x (15 - 1) each."""
    s = build(P, [COLOSSUS, STALKER, ZEALOT, ZEALOT, ZEALOT, ZEALOT, ZEALOT],
              pos={0: (10.0, 16.0), 2: (15.0, 16.0), 3: (15.0, 17.2), 4: (15.0, 14.8)},
              shield={2: 0.0, 3: 0.0, 4: 20.0})
    out, credit, _ = substep(P, s, target={0: 2})
    np.testing.assert_allclose(np.asarray(out.hp)[2:5], [72.0, 72.0, 91.0], **TOL)
    assert credit == 28 + 28 + 20 + 9


# ---- cooldowns ----------------------------------------------------------------------------------
def test_cooldown_gates_fire_then_resets():
    """Cooldown 2.5 dt: no shot in sub-steps 1 and 2 (the unit holds), a shot in sub-step 3, cooldown
    back to 0.61; a cooldown below dt fires in the first sub-step."""
    s = build(T, [MARINE, MARINE, MARINE, MARINE, MARINE], pos={0: (10, 10), 3: (14, 10), 1: (10, 20), 4: (14, 20)},
              cooldown={0: 2.5 * T.dt, 1: 0.9 * T.dt})
    hp3 = []
    for k in range(3):
        s, _, _ = substep(T, s, target={0: 3, 1: 4}, move={0: (0.2, 0.0)})
        hp3.append(float(s.hp[3]))
        if k == 0:
            assert float(s.hp[4]) == 39.0
            np.testing.assert_allclose(float(s.cooldown[1]), 0.61, **TOL)
    assert hp3 == [45.0, 45.0, 39.0]
    np.testing.assert_allclose(float(s.cooldown[0]), 0.61, **TOL)
    assert float(s.pos[0, 0]) == 10.0


# ---- shields regenerate --------------------------------------------------------------------------
def test_shield_regeneration_after_10s():
    """2 per second once 10 s have passed without damage, up to the maximum; not while being hit."""
    s = build(P, [STALKER, STALKER, STALKER, ZEALOT, ZEALOT, STALKER, ZEALOT], pos={5: (10.0, 16.0), 6: (14.0, 16.0)},
              shield={0: 40.0, 1: 40.0, 2: 79.9, 3: 10.0, 4: 10.0, 6: 10.0},
              since={0: 9.0, 1: 10.0, 2: 30.0, 3: 15.0, 4: 0.0, 6: 20.0})
    out, _, _ = substep(P, s, target={5: 6})  # an enemy stalker shoots its own zealot (struck resets)
    want_shield = [40.0, 40.0 + 2 * P.dt, 80.0, 10.0 + 2 * P.dt, 10.0, 80.0, 0.0]
    np.testing.assert_allclose(np.asarray(out.shield), want_shield, **TOL)
    assert float(out.hp[6]) == 100.0 - 2.0 and float(out.since_damage[6]) == 0.0


# ---- medivac --------------------------------------------------------------------------------------
def test_medivac_heal_amount_and_energy():
    """min(12.6 dt, 3 energy, deficit), 1 energy per 3 hp, energy regenerates 0.7875/s."""
    dt = T.dt
    s = build(T, [MEDIVAC, MARINE, MEDIVAC, MARINE, MARINE], pos={0: (10, 10), 1: (12, 10), 2: (10, 20), 3: (30, 20)},
              hp={1: 20.0, 3: 44.5}, energy={0: 50.0})
    out, _, _ = substep(T, s, target={0: 1})
    np.testing.assert_allclose(float(out.hp[1]), 20.0 + 12.6 * dt, **TOL)
    np.testing.assert_allclose(float(out.energy[0]), 50.0 - 12.6 * dt / 3 + 0.7875 * dt, **TOL)
    np.testing.assert_allclose(float(out.energy[2]), 50.0 + 0.7875 * dt, **TOL)
    # deficit-limited: 0.5 hp for 1/6 energy (an enemy medivac healing its own marine)
    s = build(T, [MARINE, MARINE, MARINE, MEDIVAC, MARINE], pos={3: (20, 10), 4: (22, 10)}, hp={4: 44.5})
    out, _, _ = substep(T, s, target={3: 4})
    assert float(out.hp[4]) == 45.0
    np.testing.assert_allclose(float(out.energy[3]), 50.0 - 0.5 / 3 + 0.7875 * dt, **TOL)
    # energy-limited: 0.1 energy heals 0.3
    s = build(T, [MEDIVAC, MARINE, MARINE, MARINE, MARINE], pos={0: (10, 10), 1: (12, 10)}, hp={1: 20.0},
              energy={0: 0.1})
    out, _, _ = substep(T, s, target={0: 1})
    np.testing.assert_allclose([float(out.hp[1]), float(out.energy[0])], [20.3, 0.7875 * dt], **TOL)


def test_medivac_energy_cap():
    """Energy regenerates up to 200, with or without healing."""
    s = build(T, [MEDIVAC, MARINE, MEDIVAC, MARINE, MARINE], pos={0: (10, 10), 1: (12, 10)}, hp={1: 20.0},
              energy={0: 200.0, 2: 199.99})
    out, _, _ = substep(T, s, target={0: 1})
    np.testing.assert_allclose(float(out.energy[0]), 200.0 - 12.6 * T.dt / 3 + 0.7875 * T.dt, **TOL)
    assert float(out.energy[2]) == 200.0


@pytest.mark.parametrize("case", ["full_hp", "non_bio", "no_energy", "dead", "enemy"])
def test_medivac_invalid_heals(case):
    """No heal of a full-hp unit, of a medivac (not bio), of a dead unit, of an enemy, or without
    energy: the order is invalid, the medivac stands still and pays nothing."""
    utype = [MEDIVAC, MEDIVAC if case == "non_bio" else MARINE, MARINE, MARINE, MARINE]
    hp = {} if case == "full_hp" else {1: 0.0 if case == "dead" else 20.0}
    hp[3] = 20.0
    s = build(T, utype, pos={0: (10, 10), 1: (12, 10), 3: (10, 12)}, hp=hp,
              energy={0: 0.0 if case == "no_energy" else 50.0})
    out, _, _ = substep(T, s, target={0: 3 if case == "enemy" else 1}, move={0: (0.3, 0.0)})
    assert float(out.hp[1]) == float(s.hp[1]) and float(out.hp[3]) == 20.0
    np.testing.assert_allclose(float(out.energy[0]), float(s.energy[0]) + 0.7875 * T.dt, **TOL)
    np.testing.assert_array_equal(np.asarray(out.pos), np.asarray(s.pos))


def test_heal_does_not_save_a_unit_killed_in_the_same_substep():
    """hp 6 (and 5) hit for 6 dies although healed; hp 7 survives at 7 - 6 + 12.6 dt."""
    for hp0 in (5.0, 6.0, 7.0):
        s = build(T, [MEDIVAC, MARINE, MARINE, MARINE, MARINE], pos={0: (10, 10), 1: (12, 10), 3: (15, 10)},
                  hp={1: hp0})
        out, credit, kills = substep(T, s, target={0: 1, 3: 1})
        want = 0.0 if hp0 <= 6.0 else hp0 - 6.0 + 12.6 * T.dt
        np.testing.assert_allclose(float(out.hp[1]), want, **TOL)
        assert credit == 0.0 and kills == 0       # damage to allies is not credited


def test_two_medivacs_heal_capped_at_max_hp():
    """Two heals on one unit are computed from the state at the start; the sum is capped at max hp."""
    s = build(T, [MEDIVAC, MEDIVAC, MARINE, MARINE, MARINE], pos={0: (10, 10), 1: (10, 12), 2: (12, 11)},
              hp={2: 44.0})
    out, _, _ = substep(T, s, target={0: 2, 1: 2})
    assert float(out.hp[2]) == 45.0


def test_medivac_chases_out_of_range_heal_target():
    """A valid heal target beyond range 4 is chased at 3.5 per second."""
    s = build(T, [MEDIVAC, MARINE, MARINE, MARINE, MARINE], pos={0: (10, 10), 1: (20, 10)}, hp={1: 20.0})
    out, _, _ = substep(T, s, target={0: 1})
    np.testing.assert_allclose(np.asarray(out.pos[0]), [10 + 3.5 * T.dt, 10], **TOL)
    assert float(out.hp[1]) == 20.0


# ---- death, movement -----------------------------------------------------------------------------
def test_dead_units_neither_move_nor_fire():
    s = build(T, [MARINE, MARINE, MARINE, MARINE, MARINE], pos={0: (10, 10), 3: (14, 10), 1: (10, 20)},
              hp={0: 0.0, 1: 0.0})
    out, credit, _ = substep(T, s, target={0: 3}, move={1: (0.2, 0.2)})
    assert float(out.hp[3]) == 45.0 and credit == 0.0
    np.testing.assert_array_equal(np.asarray(out.pos), np.asarray(s.pos))
    np.testing.assert_array_equal(np.asarray(out.hp)[:2], [0.0, 0.0])


def test_unit_killed_this_substep_does_not_move():
    s = build(T, [MARINE, MARINE, MARINE, MARINE, MARINE], pos={0: (10, 10), 3: (14, 10)}, hp={0: 3.0})
    out, _, _ = substep(T, s, target={3: 0}, move={0: (0.0, 0.2)})
    assert float(out.hp[0]) == 0.0 and float(out.pos[0, 1]) == 10.0


@pytest.mark.parametrize("target_pos, moved", [((20.0, 10.0), 3.15 * T.dt), ((15.9, 10.0), 0.15),
                                               ((16.0, 11.0), 3.15 * T.dt)])
def test_chase_moves_toward_target_and_stops_at_range(target_pos, moved):
    """An out-of-range target is chased along the centre line by speed dt, never closer than range."""
    s = build(T, [MARINE, MARINE, MARINE, MARINE, MARINE], pos={0: (10, 10), 3: target_pos})
    out, _, _ = substep(T, s, target={0: 3}, move={0: (0.0, -0.2)})
    d = np.subtract(target_pos, (10.0, 10.0))
    np.testing.assert_allclose(np.asarray(out.pos[0]), np.array([10.0, 10.0]) + d / np.hypot(*d) * moved, **TOL)
    assert float(out.hp[3]) == 45.0


def test_chaser_that_reached_range_fires():
    """An ally marine at (10, 10) chases an idle enemy marine at (10 + dx, 10 + dy); it stops at range
    and, being in range, fires on a later sub-step. Without the range slack, float32 left some
    layouts ((13, 15) among them) about 5e-7 beyond range, where the chase step max(gap - range, 0)
    no longer moved the chaser: it never fired."""
    step = jitted(T, "_substep")
    t, m = orders(T, {0: 3})
    never = []
    for dx in range(3, 8):
        for dy in range(0, 6):
            if np.hypot(dx, dy) - 0.75 <= 5.0:
                continue
            s = build(T, [MARINE] * 5, pos={0: (10, 10), 3: (10 + dx, 10 + dy)})
            for _ in range(16):   # the farthest needs 11 sub-steps of 3.15 dt to reach range
                s, _, _ = step(s, jnp.asarray(t), jnp.asarray(m))
            if float(s.hp[3]) == 45.0:
                never.append((dx, dy))
    assert never == []


def test_move_orders_clipped_at_map_edge():
    s = build(T, [MARINE, MARINE, MARINE, MARINE, MARINE], pos={0: (0.1, 16.0), 1: (16.0, 31.9), 2: (31.95, 0.05),
                                                                3: (5.0, 5.0)})
    d = 3.15 * T.dt
    out, _, _ = substep(T, s, move={0: (-d, 0), 1: (0, d), 2: (d, -d), 3: (0, d)})
    np.testing.assert_allclose(np.asarray(out.pos)[:4], [[0.0, 16.0], [16.0, 32.0], [32.0, 0.0], [5.0, 5.0 + d]],
                               **TOL)


def test_invalid_target_means_standing_still():
    """An order on a dead target is invalid: no move along the move order either."""
    s = build(T, [MARINE, MARINE, MARINE, MARINE, MARINE], pos={0: (10, 10), 3: (20, 10)}, hp={3: 0.0})
    out, _, _ = substep(T, s, target={0: 3}, move={0: (0.2, 0.0)})
    np.testing.assert_array_equal(np.asarray(out.pos[0]), [10.0, 10.0])


# ---- credit and reward -----------------------------------------------------------------------------
def test_kill_and_damage_credit_no_overkill():
    """Two marines on an enemy marine with 4 hp: credit 4 (not 12), one kill; shield + hp credited
    for a protoss kill (5 shield + 3 hp)."""
    s = build(T, [MARINE, MARINE, MARINE, MARINE, MARINE], pos={0: (10, 10), 1: (10, 12), 3: (14, 11)}, hp={3: 4.0})
    out, credit, kills = substep(T, s, target={0: 3, 1: 3})
    assert float(out.hp[3]) == 0.0 and credit == 4.0 and kills == 1
    s = build(P, [STALKER, STALKER, ZEALOT, ZEALOT, ZEALOT, ZEALOT, ZEALOT], pos={0: (10, 10), 2: (14, 10)},
              hp={2: 3.0}, shield={2: 5.0})
    out, credit, kills = substep(P, s, target={0: 2})
    assert credit == 8.0 and kills == 1 and float(out.shield[2]) == 0.0


def finish_both(env, s: SMACState, credit, kills):
    _, out, reward, term, trunc, info = jitted(env, "_finish")(s, jnp.float32(credit), jnp.int32(kills))
    won = bool(np.all(np.asarray(s.hp)[env.n_units:] <= 0) and np.any(np.asarray(s.hp)[:env.n_units] > 0))
    r, new_credit = R.reward(env.race, np.asarray(s.utype), env.n_units, float(s.damage_credit), credit, kills, won)
    np.testing.assert_allclose(np.asarray(reward), np.full(env.n_units, r), **TOL)
    np.testing.assert_allclose(float(out.damage_credit), new_credit, **TOL)
    assert bool(info["won"]) == won
    return float(reward[0]), bool(term[0]), bool(info["won"])


def test_reward_formula_cap_and_win():
    """(capped credit increase + 10 kills + 200 won) * 20 / (enemy max hp + shields + 10 M + 200); an
    episode's return is at most 20."""
    utype = [MARINE, MARINE, MEDIVAC, MARAUDER, MARINE]
    cap = 125.0 + 45.0
    scale = 20.0 / (cap + 20.0 + 200.0)
    s = build(T, utype)
    r, term, won = finish_both(T, s, 30.0, 0)
    assert abs(r - 30.0 * scale) < 1e-5 and not term and not won
    s = build(T, utype, damage_credit=cap - 1.0, hp={3: 0.0})
    r, term, won = finish_both(T, s, 50.0, 1)
    assert abs(r - 11.0 * scale) < 1e-5 and not won
    # the whole episode: credit far beyond the cap, both kills, the win -> return exactly 20
    total, credit = 0.0, 0.0
    for c, kills, dead in [(100.0, 0, {}), (100.0, 1, {3: 0.0}), (400.0, 1, {3: 0.0, 4: 0.0})]:
        s = build(T, utype, damage_credit=credit, hp=dead)
        r, term, won = finish_both(T, s, c, kills)
        credit = min(credit + c, cap)
        total += r
    assert won and term and abs(total - 20.0) < 1e-4


def test_draw_is_not_a_win():
    s = build(T, [MARINE, MARINE, MARINE, MARINE, MARINE], hp={0: 0.0, 1: 0.0, 2: 0.0, 3: 0.0, 4: 0.0})
    _, term, won = finish_both(T, s, 10.0, 2)
    assert term and not won


def test_step_win_reward():
    """Through env.step: three allies kill both weakened enemies in the first sub-step and win."""
    s = build(T, [MARINE, MARINE, MARAUDER, MARINE, MARINE],
              pos={0: (10, 10), 1: (10, 12), 2: (10, 14), 3: (14, 10.5), 4: (14, 13.5)}, hp={3: 2.0, 4: 3.0})
    _, r, term, won = step_both(T, s, [6, 7, 6])
    assert won and term
    np.testing.assert_allclose(r, (5.0 + 20.0 + 200.0) * 20.0 / (90.0 + 20.0 + 200.0), **TOL)


# ---- legal actions --------------------------------------------------------------------------------
def test_avail_actions_exact_terran():
    """Dead -> only no-op; moves illegal where a full step leaves the map; attack only on living enemies
    in range; the padding target column never legal; heals only on damaged, living, bio allies in range."""
    s = build(T, [MARINE, MEDIVAC, MARINE, MARINE, MARAUDER],
              pos={0: (0.5, 31.0), 1: (3.0, 28.0), 2: (1.0, 27.0), 3: (5.0, 31.0), 4: (12.0, 31.0)},
              hp={2: 20.0})
    a = avail_both(T, s)
    # marine 0: stop, S, E legal; N (31 + 1.125 > 32) and W illegal; enemy 0 in range, enemy 1 not
    np.testing.assert_array_equal(a[0], [0, 1, 0, 1, 1, 0, 1, 0, 0])
    np.testing.assert_array_equal(a[1], [0, 1, 1, 1, 1, 1, 0, 0, 1])   # heals marine 2 only
    s2 = s.replace(hp=s.hp.at[2].set(45.0).at[0].set(0.0))
    a = avail_both(T, s2)
    np.testing.assert_array_equal(a[0], [1, 0, 0, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(a[1, 6:], [0, 0, 0])                 # nobody damaged
    s3 = s.replace(energy=s.energy.at[1].set(0.0))
    assert not avail_both(T, s3)[1, 6:].any()                           # no energy
    s4 = s.replace(hp=s.hp.at[3].set(0.0))
    assert not avail_both(T, s4)[0, 6:].any()                           # dead enemy
    s5 = s.replace(pos=s.pos.at[2].set(jnp.array([3.0, 28.0 - 6.2])))
    assert not avail_both(T, s5)[1, 6:].any()       # damaged ally beyond reach: centres 6.2 apart, edges 5.1 > 4
    s6 = s.replace(pos=s.pos.at[2].set(jnp.array([3.0, 28.0 - 5.9])))
    assert avail_both(T, s6)[1, 8]                  # within SMAC's shooting range (6) though beyond heal range 4


def test_avail_actions_exact_protoss_melee():
    """A zealot (range 0.1 between edges) may order attacks on enemies whose centres are within SMAC's
    shooting range 6 (it walks up to them); a colossus on those within its own range 7 between edges
    (centres 8.4 apart); moves at the map edge by 4.13 / 3.15 per second."""
    s = build(P, [ZEALOT, STALKER, ZEALOT, ZEALOT, ZEALOT, ZEALOT, ZEALOT],
              pos={0: (10.0, 10.0), 2: (11.05, 10.0), 3: (10.0, 15.9), 4: (10.0, 16.1), 1: (31.0, 1.0)})
    a = avail_both(P, s)
    np.testing.assert_array_equal(a[0, 6:], [1, 1, 0, 0, 0])
    c = build(P, [COLOSSUS, STALKER, ZEALOT, ZEALOT, ZEALOT, ZEALOT, ZEALOT],
              pos={0: (10.0, 10.0), 2: (18.4, 10.0), 3: (18.6, 10.0), 1: (31.0, 1.0)})
    np.testing.assert_array_equal(avail_both(P, c)[0, 6:8], [1, 0])   # edges 6.9 <= 7 and 7.1 > 7
    np.testing.assert_array_equal(a[1, 1:6], [1, 1, 0, 0, 1])          # 1.475 step: S and E leave the map


@pytest.mark.parametrize("env", [P5, T5], ids=["protoss", "terran"])
def test_avail_actions_random_states(env):
    """Random layouts, hp (some dead) and energies: the mask equals the reference exactly."""
    rng = np.random.default_rng(0)
    base = build(env, np.zeros(env.n_all, np.int32))
    for _ in range(40):
        u = env.n_all
        utype = rng.integers(0, 3, u).astype(np.int32)
        max_hp = np.array([t.hp for t in R.unit_types(env.race, utype)])
        hp = np.where(rng.random(u) < 0.2, 0.0, np.where(rng.random(u) < 0.5, max_hp, max_hp * rng.random(u)))
        cluster = rng.random() < 0.5
        pos = rng.uniform(10, 20, (u, 2)) if cluster else rng.uniform(-0.5, 32.5, (u, 2)).clip(0, 32)
        s = base.replace(pos=jnp.asarray(pos, jnp.float32), hp=jnp.asarray(hp, jnp.float32),
                         utype=jnp.asarray(utype), energy=jnp.asarray(rng.choice([0.0, 0.5, 50.0], u), jnp.float32))
        avail_both(env, s)


def test_illegal_actions_execute_as_stop():
    """Attack on an out-of-range, a dead or a non-existent enemy, a heal on a full-hp ally, a move off
    the map, an index out of range: all stop (no damage, no move); a dead unit's action is a no-op."""
    utype = [MARINE, MEDIVAC, MARINE, MARINE, MARINE]
    s = build(T, utype, pos={0: (2.0, 16.0), 1: (2.0, 18.0), 2: (2.0, 0.5), 3: (30.0, 16.0), 4: (30.0, 20.0)})
    for actions in ([6, 6, 3], [8, 7, 99], [7, 1, -5]):
        out, r, _, _ = step_both(T, s, actions)
        np.testing.assert_array_equal(np.asarray(out.last_action), [1, 1, 1])
        np.testing.assert_array_equal(np.asarray(out.pos)[:3], np.asarray(s.pos)[:3])
        assert r == 0.0 and np.all(np.asarray(out.hp)[3:] == 45.0)
    s = s.replace(hp=s.hp.at[4].set(0.0).at[2].set(0.0))
    out, r, _, _ = step_both(T, s, [7, 6, 6])
    np.testing.assert_array_equal(np.asarray(out.last_action), [1, 1, 0])
    assert r == 0.0


# ---- whole steps, the opponent included ---------------------------------------------------------------
@pytest.mark.parametrize("env", [P5, T5], ids=["protoss", "terran"])
def test_steps_match_reference_on_rollouts(env):
    """Random legal actions from reset; every step's JAX result equals the reference step from the same
    state (the opponent's script and the sub-steps included). Then mirror steps."""
    rng = np.random.default_rng(1)
    _, s = jitted(env, "reset")(jax.random.PRNGKey(7))
    fights = 0
    for _ in range(40):
        avail = avail_both(env, s)
        actions = [rng.choice(np.flatnonzero(row)) for row in avail]
        hp_before = np.asarray(s.hp).sum()
        s, _, term, _ = step_both(env, s, actions)
        fights += np.asarray(s.hp).sum() < hp_before
        if term:
            break
    _, s = jitted(env, "reset")(jax.random.PRNGKey(8))
    for _ in range(40):
        hp_before = np.asarray(s.hp).sum()
        s, _, term, _ = step_both(env, s, None, name="mirror")
        fights += np.asarray(s.hp).sum() < hp_before
        if term:
            break
    print(env.name, "steps with damage:", fights)
    assert fights >= 5


def test_attack_order_whose_target_dies_passes_to_the_closest_enemy_in_range():
    """Allies 0 and 1 (marines) are ordered onto enemy 3 (hp 1). Ally 1 fires at once and kills it;
    ally 0's weapon is ready one sub-step later, when its order passes to the closest living enemy
    in range: enemy 4 (nearer than enemy 5) takes the hit, enemy 5 none."""
    env = envs.make("terran_5v5", n_units=3, n_enemies=3)
    _, s = env.reset(jax.random.PRNGKey(0))
    pos = jnp.array([[10.0, 10.0], [11.0, 10.0], [2.0, 28.0], [10.0, 14.0], [13.0, 10.0], [10.0, 5.5]])
    cooldown = jnp.array([1.5 * env.dt, 0.0, 9, 9, 9, 9])
    s = s.replace(pos=pos, utype=jnp.zeros(6, jnp.int32), hp=jnp.array([45.0, 45, 45, 1, 45, 45]),
                  shield=jnp.zeros(6), cooldown=cooldown, energy=jnp.zeros(6))
    actions = jnp.array([6, 6, 1], jnp.int32)      # both attack enemy 0 (unit 3); ally 2 stops
    _, out, *_ = jax.jit(env.step)(jax.random.PRNGKey(1), s, actions)
    ref, *_ = R.step("terran", {k: np.asarray(getattr(s, k)) for k in s.__dataclass_fields__}, np.asarray(actions),
                     3, env.substeps)
    np.testing.assert_allclose(np.asarray(out.hp), [45.0, 45, 45, 0, 39, 45], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out.hp), ref["hp"], rtol=1e-5, atol=1e-5)


# ---- episode starts -------------------------------------------------------------------------------------
@pytest.mark.parametrize("env", [P5, T5], ids=["protoss", "terran"])
def test_reset_draws_the_documented_start_distribution(env):
    """4000 resets against the module docstring's episode rules: unit types at 0.45 / 0.45 / 0.10 and
    the same for both teams, no medivac-only team; half *reflect* starts (allies in the left half,
    enemies at the mirror images), half *surrounded* (allies within 1 of the centre, enemies in 1..4
    groups, uniform, on distinct diagonals at a distance in [6, 9], each within 1 of its group's
    point); every unit at full hp / shield, cooldowns uniform in [0, cooldown)."""
    k, n = 4000, env.n_units
    _, s = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), k))
    s = jax.tree_util.tree_map(np.asarray, s)
    utype = s.utype
    np.testing.assert_array_equal(utype[:, :n], utype[:, n:])
    freq = np.bincount(utype[:, :n].ravel(), minlength=3) / utype[:, :n].size
    np.testing.assert_allclose(freq, [0.45, 0.45, 0.10], atol=0.015)
    assert not np.any(np.all(utype[:, :n] == 2, axis=1)) or env.race == "protoss"
    table = R.unit_types(env.race, np.arange(3))
    np.testing.assert_array_equal(s.hp, np.array([t.hp for t in table])[utype])
    np.testing.assert_array_equal(s.shield, np.array([t.shield for t in table])[utype])
    cd_max = np.array([t.cooldown for t in table])[utype]
    frac = s.cooldown[cd_max > 0] / cd_max[cd_max > 0]
    assert np.all((frac >= 0) & (frac < 1)) and abs(frac.mean() - 0.5) < 0.02
    assert np.all(s.cooldown[cd_max == 0] == 0)

    pos = s.pos
    ally, enemy = pos[:, :n], pos[:, n:]
    reflect = np.all(np.abs(enemy[..., 0] - (32.0 - ally[..., 0])) < 1e-4, axis=1) & np.all(
        np.abs(enemy[..., 1] - ally[..., 1]) < 1e-6, axis=1)
    assert abs(reflect.mean() - 0.5) < 0.03
    a = ally[reflect]
    assert np.all((a[..., 0] >= 0) & (a[..., 0] <= 16) & (a[..., 1] >= 0) & (a[..., 1] <= 32))
    assert a[..., 0].std() > 4 and a[..., 1].std() > 8          # spread over the half, not a point
    sur_ally, sur_enemy = ally[~reflect] - 16.0, enemy[~reflect] - 16.0
    assert np.all(np.abs(sur_ally) <= 1.0 + 1e-5)
    quadrant = (sur_enemy[..., 0] > 0) * 2 + (sur_enemy[..., 1] > 0)         # which diagonal
    diag = np.stack([np.where(sur_enemy[..., 0] > 0, 1.0, -1.0), np.where(sur_enemy[..., 1] > 0, 1.0, -1.0)],
                    -1) / np.sqrt(2.0)
    along = np.sum(sur_enemy * diag, -1)
    across = np.abs(sur_enemy[..., 0] * diag[..., 1] - sur_enemy[..., 1] * diag[..., 0])
    assert np.all((along >= 6 - np.sqrt(2) - 1e-4) & (along <= 9 + np.sqrt(2) + 1e-4))
    assert np.all(across <= np.sqrt(2) + 1e-4)
    groups = np.array([len(set(q)) for q in quadrant])
    counts = np.bincount(groups, minlength=5)[1:] / len(groups)
    np.testing.assert_allclose(counts, 0.25, atol=0.035)
    # which enemy joins which group is random too: with 2 groups of a random split of 5 (sizes 3 / 2),
    # enemies 0 and 1 share a diagonal with probability (3 * 2 + 2 * 1) / (5 * 4) = 0.4
    two = groups == 2
    np.testing.assert_allclose(np.mean(quadrant[two, 0] == quadrant[two, 1]), 0.4, atol=0.08)
    # one distance per episode: enemies of one episode agree on it within the jitter
    spread = along.max(1) - along.min(1)
    assert np.all(spread <= 2 * np.sqrt(2) + 1e-4)
    np.testing.assert_allclose(np.mean(along.mean(1)), 7.5, atol=0.1)


def test_start_ranks_are_a_permutation_even_with_ties():
    """The start's random orders (diagonals, group membership) come from ranks of uniforms; a tie of
    two float32 draws must still give a permutation (else a group could get no diagonal)."""
    from envs.smac.env import StarCraftLike
    u = jnp.array([0.5, 0.5, 0.1, 0.5, 0.9], jnp.float32)
    np.testing.assert_array_equal(np.asarray(StarCraftLike._ranks(u)), [1, 2, 0, 3, 4])
    np.testing.assert_array_equal(np.sort(np.asarray(StarCraftLike._ranks(jnp.zeros(4)))), np.arange(4))


@pytest.mark.parametrize("env", [P5, T5, P, T], ids=["protoss", "terran", "protoss_2v5", "terran_3v2"])
def test_observations_and_global_state_match_the_reference(env):
    """The observation of every agent and the critic's state, entry by entry, against the numpy
    reference written from the docstring, on states along a random legal rollout (some units dead,
    shields down, medivacs with spent energy)."""
    rng = np.random.default_rng(2)
    _, s = jitted(env, "reset")(jax.random.PRNGKey(11))
    checked = dead_seen = 0
    for t in range(60):
        st = {k: np.asarray(getattr(s, k)) for k in ("pos", "hp", "shield", "cooldown", "energy", "utype")}
        args = (env.race, st["pos"], st["hp"], st["shield"], st["cooldown"], st["energy"], st["utype"],
                env.n_units, env.n_enemies)
        np.testing.assert_allclose(np.asarray(jitted(env, "observe")(s)), R.observe(*args), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(jitted(env, "global_state")(s)),
                                   R.global_state(*args, np.asarray(s.last_action), int(s.step), env.max_steps),
                                   rtol=1e-5, atol=1e-5)
        checked += 1
        dead_seen += int(np.any(st["hp"] <= 0))
        avail = np.asarray(jitted(env, "avail_actions")(s))
        actions = jnp.asarray([rng.choice(np.flatnonzero(row)) for row in avail], jnp.int32)
        _, s, _, term, _, _ = jitted(env, "step")(jax.random.PRNGKey(t), s, actions)
        if bool(term[0]):
            _, s = jitted(env, "reset")(jax.random.PRNGKey(100 + t))
    assert checked == 60 and dead_seen > 5
