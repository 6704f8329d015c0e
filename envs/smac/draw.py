"""Matplotlib frame of a StarCraft-like battle (called through ``StarCraftLike.draw`` by envs.render):
units as discs of their true radius, coloured by team, lettered by type (``LETTERS``); hp (green) and shield
(cyan) bars above each; attack lines (team colour) and heal lines (green, dashed) of the allies'
last orders and of the opponent's current ones; dead units as grey crosses."""
from __future__ import annotations

from typing import Any

import matplotlib.patches
import numpy as np


TEAM_COLORS = ((0.20, 0.45, 0.85), (0.85, 0.20, 0.15))
LETTERS = {"marine": "Mr", "marauder": "Md", "medivac": "Mv", "zealot": "Z", "stalker": "S", "colossus": "C"}
HP_COLOR, SHIELD_COLOR, HEAL_COLOR = (0.15, 0.70, 0.25), (0.20, 0.75, 0.90), (0.10, 0.60, 0.20)


def draw_smac(env: Any, ax: Any, state: Any) -> None:
    pos = np.asarray(state.pos, float)
    hp, shield = np.asarray(state.hp, float), np.asarray(state.shield, float)
    utype = np.asarray(state.utype)
    n = env.n_units
    side = env.map_size
    ax.add_patch(matplotlib.patches.Rectangle((0, 0), side, side, fill=False, edgecolor="black", lw=1.0))
    # order lines first, under the units
    enemy_target, _ = env.scripted_orders(state, team=1)
    targets = np.concatenate([_ally_targets(env, state), np.asarray(enemy_target)[n:]])
    for u, t in enumerate(targets):
        if t < 0 or hp[u] <= 0 or hp[t] <= 0:
            continue
        heal = bool(env.types[utype[u]].healer)
        ax.plot(*zip(pos[u], pos[t]), color=HEAL_COLOR if heal else TEAM_COLORS[int(env.team[u])],
                ls="--" if heal else "-", lw=0.9, alpha=0.8, zorder=1)
    for u in range(env.n_all):
        kind = env.types[utype[u]]
        if hp[u] <= 0:
            ax.plot(*pos[u], marker="x", ms=6, color="0.6", zorder=2)
            continue
        color = TEAM_COLORS[int(env.team[u])]
        ax.add_patch(matplotlib.patches.Circle(pos[u], kind.radius, facecolor=color, edgecolor="black",
                                               lw=0.6, alpha=0.85, zorder=3))
        ax.text(*pos[u], LETTERS.get(kind.name, kind.name[:2]), ha="center", va="center", fontsize=6, color="white", zorder=4)
        w, y = 1.6, pos[u, 1] + kind.radius + 0.35
        ax.add_patch(matplotlib.patches.Rectangle((pos[u, 0] - w / 2, y), w * hp[u] / kind.hp, 0.22,
                                                  color=HP_COLOR, zorder=4))
        if kind.shield > 0:
            ax.add_patch(matplotlib.patches.Rectangle((pos[u, 0] - w / 2, y + 0.26), w * shield[u] / kind.shield,
                                                      0.22, color=SHIELD_COLOR, zorder=4))
    ax.set_xlim(-0.5, env.map_size + 0.5)
    ax.set_ylim(-0.5, env.map_size + 0.5)


def _ally_targets(env: Any, state: Any) -> np.ndarray:
    """Unit index each ally's last action aimed at (-1 for none)."""
    act = np.asarray(state.last_action)
    healer = np.array([env.types[t].healer for t in np.asarray(state.utype)[:env.n_units]])
    j = act - env.first_target
    return np.where(act >= env.first_target, np.where(healer, j, env.n_units + j), -1)
