"""Swarm search and rescue: ``SearchAndRescue`` (rules in envs/sar/env.py) and its presets.

Registry names: ``sar`` (continuous) and ``sar_discrete`` (2 scouts, 2 rescuers, 6 victims) and
``sar_swarm`` (8 scouts, 8 rescuers, 24 victims, arena x2, 400 steps; every other keyword,
``continuous`` included, may still be given).
"""
from __future__ import annotations

import inspect

from envs.sar.env import SARState, SearchAndRescue
from envs.sar.scripted import scripted_policy

SWARM_DEFAULTS = dict(n_scouts=8, n_rescuers=8, n_victims=24, arena=2.0, max_steps=400)


def sar_swarm(**kwargs) -> SearchAndRescue:
    env = SearchAndRescue(**{**SWARM_DEFAULTS, **kwargs})
    env.name = "sar_swarm"
    return env


# advertise the real keywords (with the swarm's defaults) so envs.make can validate them
_params = [p.replace(default=SWARM_DEFAULTS.get(name, p.default))
           for name, p in inspect.signature(SearchAndRescue.__init__).parameters.items() if name != "self"]
sar_swarm.__signature__ = inspect.Signature(
    [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in _params])
del _params

__all__ = ["SARState", "SearchAndRescue", "sar_swarm", "scripted_policy", "SWARM_DEFAULTS"]
