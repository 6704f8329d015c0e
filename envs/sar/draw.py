"""Matplotlib frame of a SAR state (called through ``SearchAndRescue.draw`` by envs.render)."""
from __future__ import annotations

from typing import Any

import matplotlib.patches
import numpy as np

SCOUT_COLOR = (0.20, 0.45, 0.85)
RESCUER_COLOR = (0.85, 0.45, 0.10)
OBSTACLE_COLOR = (0.35, 0.35, 0.35)
# victims: hidden (not yet detected), detected, rescued
VICTIM_COLORS = ((0.80, 0.80, 0.80), (0.85, 0.10, 0.10), (0.10, 0.65, 0.20))
COVERAGE_CMAP = "Blues"


def draw_sar(env: Any, ax: Any, state: Any) -> None:
    a = env.arena
    visited = np.asarray(state.visited, float)
    # coverage first (lowest layer); pale so that everything else stays readable
    ax.imshow(visited, origin="lower", extent=(-a, a, -a, a), cmap=COVERAGE_CMAP, vmin=0.0, vmax=4.0,
              interpolation="nearest", zorder=0)
    ax.add_patch(matplotlib.patches.Rectangle((-a, -a), 2 * a, 2 * a, fill=False, edgecolor="black", lw=1.0))
    for c, r in zip(np.asarray(state.obstacle_pos), np.asarray(state.obstacle_radius)):
        ax.add_patch(matplotlib.patches.Circle(c, r, facecolor=OBSTACLE_COLOR, edgecolor="black",
                                               alpha=0.8, hatch="//", zorder=1))
    status = np.asarray(state.detected).astype(int) + np.asarray(state.rescued).astype(int)
    for p, k in zip(np.asarray(state.victim_pos), status):
        ax.plot(*p, marker="X" if k < 2 else "P", ms=8, color=VICTIM_COLORS[k], mec="black", mew=0.5, zorder=2)
    pos = np.asarray(state.pos)
    for i, p in enumerate(pos):
        color = RESCUER_COLOR if env.is_rescuer[i] else SCOUT_COLOR
        ax.add_patch(matplotlib.patches.Circle(p, float(env.sensor[i]), fill=False, edgecolor=color,
                                               lw=0.6, ls="--", alpha=0.7, zorder=3))
        ax.add_patch(matplotlib.patches.Circle(p, float(env.radius[i]), facecolor=color, edgecolor="black",
                                               lw=0.6, zorder=4))
    ax.plot(*env.base, marker="s", ms=6, color="black", zorder=1)  # the base the UAVs start from
    lim = 1.05 * a
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
