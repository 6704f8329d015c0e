"""Scripted and random SAR baselines: ``evaluate(env, policy, key, episodes)`` plays fresh episodes
in one vmapped call and returns each one's normalized return (rescued / victims at episode end, the
paper's Fig. 3 axis) and team return. The table of the scripted and random policies is
``experiments/sar_baselines.py``.
"""
from __future__ import annotations

from typing import Callable, Dict

import jax
import numpy as np

from envs.sar.env import SearchAndRescue
from envs.wrappers import first_episodes

SAR_NAMES = ("sar", "sar_discrete", "sar_swarm")


def evaluate(env: SearchAndRescue, policy: Callable, key: jax.Array, episodes: int) -> Dict[str, np.ndarray]:
    """Per-episode normalized and team returns of ``policy(key, obs)`` over fresh episodes."""
    r = jax.device_get(jax.jit(lambda ks: first_episodes(env, policy, ks))(jax.random.split(key, episodes)))
    if not r["done"].all():  # cannot happen: every episode is truncated at max_steps
        raise RuntimeError(f"{int((~r['done']).sum())} episodes did not end within max_steps={env.max_steps}")
    return {"normalized_return": r["normalized_return"], "team_return": r["team_return"]}
