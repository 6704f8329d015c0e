"""Algorithm families behind one protocol (``pemjax.algorithms.base``).

Every fact about an algorithm is its ``AlgoSpec`` in ``pemjax.algorithms.registry`` (family,
label, action spaces, sequential or not, its learner, the config defaults it sets, the loss its
benchmarks check); the tables here are derived from it. ``make(cfg, env)`` builds the family of
``cfg.algo``. Family modules are imported only when built, so that ``pemjax.config`` can read the
names without importing any of them.
"""
from __future__ import annotations

import importlib
from typing import Dict, Optional, Tuple

from pemjax.algorithms.actor import ActorUpdate
from pemjax.algorithms.critic import CriticUpdate
from pemjax.algorithms.losses import critic_loss, haa2c_actor_objective, happo_actor_objective
from pemjax.algorithms.registry import FAMILY_CLASSES, SPECS, AlgoSpec, label, spec

#: module name -> (class name, algorithm names it trains)
FAMILIES: Dict[str, Tuple[str, Tuple[str, ...]]] = {
    module: (cls, tuple(s.name for s in SPECS.values() if s.family == module))
    for module, cls in FAMILY_CLASSES.items()}

#: every algorithm name, in the order the CLI lists them
ALGOS: Tuple[str, ...] = tuple(SPECS)

#: the action space an algorithm needs; an algorithm not listed trains on either
ACTION_SPACE: Dict[str, str] = {s.name: s.action_spaces[0] for s in SPECS.values() if len(s.action_spaces) == 1}


def algos_for(continuous: bool, family: Optional[str] = None) -> Tuple[str, ...]:
    """The algorithms (of ``family``, default all) that train on a continuous / discrete action space."""
    space = "continuous" if continuous else "discrete"
    return tuple(a for a in ALGOS if ACTION_SPACE.get(a, space) == space and (family is None or family_of(a) == family))


def family_of(algo: str) -> str:
    return spec(algo).family


def make(cfg, env):
    """The family object (``base.Algorithm``) that trains ``cfg.algo`` on ``env``."""
    module = family_of(cfg.algo)
    cls = getattr(importlib.import_module(f"pemjax.algorithms.{module}"), FAMILY_CLASSES[module])
    return cls(cfg, env)


__all__ = ["ACTION_SPACE", "ALGOS", "AlgoSpec", "FAMILIES", "SPECS", "ActorUpdate", "CriticUpdate", "algos_for",
           "critic_loss", "family_of", "haa2c_actor_objective", "happo_actor_objective", "label", "make", "spec"]
