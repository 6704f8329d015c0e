"""Unit tables of the StarCraft-like micro-battles (StarCraft II, Legacy of the Void figures).

Times are game seconds, distances map units. Each race has three unit types, indexed 0..2 in the
order of ``RACES[race]``; the observation's unit-type one-hot uses that index. Every number here
is a fact about the game carried over as data; the combat rules that use them are in
``envs.smac.env``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Tuple

import numpy as np


@dataclass(frozen=True)
class UnitType:
    name: str
    hp: float
    shield: float
    armour: float
    #: damage per hit and hits per attack (0 for the medivac, which heals instead)
    damage: float
    hits: int
    #: extra damage per hit against targets with attribute ``bonus_vs`` ("" = none)
    bonus: float
    bonus_vs: str
    #: seconds between attacks
    cooldown: float
    #: weapon (or heal) range, measured between unit edges
    range: float
    sight: float
    speed: float
    radius: float
    light: bool
    armoured: bool
    bio: bool
    splash: bool = False
    healer: bool = False


MARINE = UnitType("marine", 45, 0, 0, 6, 1, 0, "", 0.61, 5, 9, 3.15, 0.375, light=True, armoured=False, bio=True)
MARAUDER = UnitType("marauder", 125, 0, 1, 10, 1, 10, "armoured", 1.07, 6, 10, 3.15, 0.5625,
                    light=False, armoured=True, bio=True)
MEDIVAC = UnitType("medivac", 150, 0, 1, 0, 0, 0, "", 0.0, 4, 11, 3.5, 0.75, light=False, armoured=True,
                   bio=False, healer=True)
ZEALOT = UnitType("zealot", 100, 50, 1, 8, 2, 0, "", 0.86, 0.1, 9, 3.15, 0.5, light=True, armoured=False, bio=True)
STALKER = UnitType("stalker", 80, 80, 1, 13, 1, 5, "armoured", 1.34, 6, 10, 4.13, 0.625,
                   light=False, armoured=True, bio=False)
COLOSSUS = UnitType("colossus", 200, 150, 1, 10, 2, 5, "light", 1.07, 7, 10, 3.15, 1.0,
                    light=False, armoured=True, bio=False, splash=True)

#: unit types of each race, in type-index order, and their draw probabilities (SMACv2's
#: ``sc2_gen_protoss`` / ``sc2_gen_terran`` distributions)
RACES: Dict[str, Tuple[UnitType, UnitType, UnitType]] = {
    "protoss": (STALKER, ZEALOT, COLOSSUS),
    "terran": (MARINE, MARAUDER, MEDIVAC),
}
TYPE_PROBS = (0.45, 0.45, 0.10)

# medivac healing (per second), its energy cost (energy per hp healed) and the energy pool
HEAL_RATE = 12.6
ENERGY_PER_HP = 1.0 / 3.0
ENERGY_MAX, ENERGY_START, ENERGY_REGEN = 200.0, 50.0, 0.7875
# protoss shields regenerate this fast after this long without damage
SHIELD_REGEN, SHIELD_DELAY = 2.0, 10.0
# a hit that reaches hp always deals at least this much
MIN_DAMAGE = 0.5
# colossus splash: units whose edge lies within this distance of the target's edge are hit too
SPLASH_RADIUS = 0.5
# SMAC's shooting range: a target action is legal for a target whose centre is this close (or
# within the unit's own range, when that reaches further); the unit approaches a target beyond its
# weapon's range by itself, as StarCraft does for an attack order (this is what makes melee units
# usable with compass moves)
SHOOT_RANGE = 6.0
# ranges are checked with this slack (map units), so that a chase that stops at range by float32
# rounding, a hair beyond it, counts as in range
RANGE_SLACK = 1e-3


def table(race: str) -> Dict[str, np.ndarray]:
    """The race's unit table as arrays indexed by type (float32 / bool), for vectorized rules."""
    types = RACES[race]
    f = lambda attr: np.array([getattr(t, attr) for t in types], np.float32)
    b = lambda attr: np.array([getattr(t, attr) for t in types], bool)
    out = {k: f(k) for k in ("hp", "shield", "armour", "damage", "cooldown", "range", "sight", "speed", "radius")}
    out["hits"] = np.array([t.hits for t in types], np.int32)
    out.update({k: b(k) for k in ("light", "armoured", "bio", "splash", "healer")})
    # bonus per hit against each target type: bonus_table[shooter_type, target_type]
    out["bonus_table"] = np.array([[s.bonus if s.bonus_vs and getattr(t, s.bonus_vs) else 0.0 for t in types]
                                   for s in types], np.float32)
    return out
