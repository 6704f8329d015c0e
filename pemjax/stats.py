"""Across-seed statistics (Agarwal et al., 2021, "Deep RL at the edge of the statistical
precipice"): mean with a Student-t 95% CI (``scipy.stats``), the interquartile mean (IQM), the
probability of improvement of one algorithm over another, and stratified percentile-bootstrap CIs
for both.

Scores are ``[runs]`` (one task) or ``[runs, tasks]``; a stratified bootstrap resamples the runs of
each task independently, with replacement, and keeps the task structure. Every bootstrap is
seeded, so the same scores give the same interval.
"""
from __future__ import annotations

import math
from typing import Callable, Tuple

import numpy as np
from scipy import stats


def t_critical_95(df: int) -> float:
    """Two-sided 95% Student-t critical value ``t_{0.975, df}`` (NaN for df < 1)."""
    return float(stats.t.ppf(0.975, df)) if df >= 1 else float("nan")


def mean_ci95(x, axis: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """Mean over ``axis`` and the half-width of its 95% CI (NaN-free inputs; 0 width for one seed)."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[axis]
    mean = x.mean(axis=axis)
    if n < 2:
        return mean, np.zeros_like(mean)
    sem = x.std(axis=axis, ddof=1) / math.sqrt(n)
    return mean, t_critical_95(n - 1) * sem


def _runs_tasks(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"scores must be [runs] or [runs, tasks]; got shape {x.shape}")
    return x


def iqm(x) -> float:
    """Interquartile mean: the mean of the middle 50% of all scores (runs x tasks pooled), i.e.
    ``scipy.stats.trim_mean(x, 0.25)``."""
    return float(stats.trim_mean(_runs_tasks(x).ravel(), 0.25))


def probability_of_improvement(x, y) -> float:
    """``P(X > Y) + P(X = Y) / 2`` for a run X of the first algorithm and a run Y of the second,
    averaged over tasks (the Mann-Whitney U statistic over ``n_x * n_y``)."""
    x, y = _runs_tasks(x), _runs_tasks(y)
    if x.shape[1] != y.shape[1]:
        raise ValueError(f"x and y must have the same tasks; got {x.shape[1]} and {y.shape[1]}")
    gt = (x[:, None, :] > y[None, :, :]).mean(axis=(0, 1))
    eq = (x[:, None, :] == y[None, :, :]).mean(axis=(0, 1))
    return float(np.mean(gt + 0.5 * eq))


def _resample(rng: np.random.Generator, x: np.ndarray) -> np.ndarray:
    """One stratified resample of ``[runs, tasks]``: each task's runs drawn with replacement."""
    idx = rng.integers(0, x.shape[0], size=x.shape)
    return np.take_along_axis(x, idx, axis=0)


def bootstrap_ci(statistic: Callable[..., float], *scores, n_boot: int = 2000, level: float = 0.95,
                 seed: int = 0) -> Tuple[float, float]:
    """Percentile CI of ``statistic(*scores)`` from ``n_boot`` stratified bootstrap resamples of
    every score array (resampled independently of each other)."""
    arrays = [_runs_tasks(s) for s in scores]
    rng = np.random.default_rng(seed)
    values = np.array([statistic(*(_resample(rng, a) for a in arrays)) for _ in range(n_boot)])
    lo, hi = np.quantile(values, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def iqm_ci(x, **kwargs) -> Tuple[float, Tuple[float, float]]:
    """IQM and its stratified-bootstrap 95% CI."""
    return iqm(x), bootstrap_ci(iqm, x, **kwargs)


def probability_of_improvement_ci(x, y, **kwargs) -> Tuple[float, Tuple[float, float]]:
    """Probability that the first algorithm improves on the second, with its bootstrap 95% CI."""
    return probability_of_improvement(x, y), bootstrap_ci(probability_of_improvement, x, y, **kwargs)
