"""StarCraft-like micro-battles: ``StarCraftLike`` (rules in envs/smac/env.py), unit tables
(envs/smac/units.py) and scripted policies (envs/smac/scripted.py).

Registry names: ``protoss_5v5``, ``terran_5v5`` (keywords ``n_units``, ``n_enemies``, ``max_steps``,
``substeps``; the name keeps saying 5v5 when the sizes change, ``env.name`` says the real ones).
"""
from envs.smac.env import SMACState, StarCraftLike

__all__ = ["SMACState", "StarCraftLike"]
