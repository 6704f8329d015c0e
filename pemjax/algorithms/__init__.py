"""Algorithm families behind one protocol (``pemjax.algorithms.base``).

``FAMILIES`` maps each family's module (under ``pemjax/algorithms/``) to the algorithm names it
trains; ``make(cfg, env)`` builds the family of ``cfg.algo``. Family modules are imported only
when built, so that ``pemjax.config`` can read the names without importing any of them.
"""
from __future__ import annotations

import importlib
from typing import Dict, Optional, Tuple

from pemjax.algorithms.actor import ActorUpdate
from pemjax.algorithms.critic import CriticUpdate
from pemjax.algorithms.losses import critic_loss, haa2c_actor_objective, happo_actor_objective

#: module name -> (class name, algorithm names it trains)
FAMILIES: Dict[str, Tuple[str, Tuple[str, ...]]] = {
    "onpolicy": ("OnPolicy", ("happo", "haa2c", "hatrpo", "mappo", "pem_happo", "pem_haa2c", "pem_hatrpo",
                              "pem_mappo")),
    "offpolicy": ("OffPolicy", ("matd3", "hatd3", "masac", "ddqn", "qmix")),
}

#: every algorithm name, in the order the CLI lists them
ALGOS: Tuple[str, ...] = tuple(a for _, names in FAMILIES.values() for a in names)

#: the action space an algorithm needs; an algorithm not listed trains on either
ACTION_SPACE: Dict[str, str] = {"matd3": "continuous", "hatd3": "continuous", "masac": "continuous",
                                "ddqn": "discrete", "qmix": "discrete"}


def algos_for(continuous: bool, family: Optional[str] = None) -> Tuple[str, ...]:
    """The algorithms (of ``family``, default all) that train on a continuous / discrete action space."""
    space = "continuous" if continuous else "discrete"
    return tuple(a for a in ALGOS if ACTION_SPACE.get(a, space) == space and (family is None or family_of(a) == family))


def family_of(algo: str) -> str:
    for module, (_, names) in FAMILIES.items():
        if algo in names:
            return module
    raise KeyError(f"unknown algorithm {algo!r}; valid: {', '.join(ALGOS)}")


def make(cfg, env):
    """The family object (``base.Algorithm``) that trains ``cfg.algo`` on ``env``."""
    module = family_of(cfg.algo)
    cls = getattr(importlib.import_module(f"pemjax.algorithms.{module}"), FAMILIES[module][0])
    return cls(cfg, env)


__all__ = ["ACTION_SPACE", "ALGOS", "FAMILIES", "algos_for", "ActorUpdate", "CriticUpdate", "critic_loss", "family_of",
           "haa2c_actor_objective", "happo_actor_objective", "make"]
