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
    return float(_poi_batched(x[None], y[None])[0])


def _draw(rng: np.random.Generator, x: np.ndarray) -> np.ndarray:
    """The run indices of one stratified resample of ``[runs, tasks]`` (each task's runs drawn with
    replacement)."""
    return rng.integers(0, x.shape[0], size=x.shape)


def _resample(rng: np.random.Generator, x: np.ndarray) -> np.ndarray:
    """One stratified resample of ``[runs, tasks]``."""
    return np.take_along_axis(x, _draw(rng, x), axis=0)


def _iqm_batched(x: np.ndarray) -> np.ndarray:
    """``iqm`` of each resample in ``[boot, runs, tasks]``."""
    return stats.trim_mean(x.reshape(x.shape[0], -1), 0.25, axis=1)


def _poi_batched(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``probability_of_improvement`` of each resample pair in ``[boot, runs, tasks]``."""
    gt = (x[:, :, None, :] > y[:, None, :, :]).mean(axis=(1, 2))
    eq = (x[:, :, None, :] == y[:, None, :, :]).mean(axis=(1, 2))
    return np.mean(gt + 0.5 * eq, axis=1)


#: statistics with a vectorized form over a leading resample axis (the bootstrap of any other
#: statistic calls it once per resample)
_BATCHED = {iqm: _iqm_batched, probability_of_improvement: _poi_batched}
#: resampled score entries per vectorized block (bounds the temporaries of ``_poi_batched``)
_BLOCK_ENTRIES = 1 << 22


def bootstrap_ci(statistic: Callable[..., float], *scores, n_boot: int = 2000, level: float = 0.95,
                 seed: int = 0) -> Tuple[float, float]:
    """Percentile CI of ``statistic(*scores)`` from ``n_boot`` stratified bootstrap resamples of
    every score array (resampled independently of each other). ``iqm`` and
    ``probability_of_improvement`` are evaluated on blocks of resamples at once; the resamples
    (the same random draws, in the same order) and so the interval are those of the one-by-one
    loop every other statistic takes."""
    arrays = [_runs_tasks(s) for s in scores]
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1; got {n_boot}")
    rng = np.random.default_rng(seed)
    batched = _BATCHED.get(statistic)
    if batched is None:
        values = np.array([statistic(*(_resample(rng, a) for a in arrays)) for _ in range(n_boot)])
    else:
        per = math.prod(a.size for a in arrays)     # >= a resample's temporaries (poi: n_x * n_y * tasks)
        block = max(1, min(n_boot, _BLOCK_ENTRIES // per))
        values = np.empty(n_boot)
        for start in range(0, n_boot, block):
            stop = min(n_boot, start + block)
            idx = [[] for _ in arrays]
            for _ in range(start, stop):                 # draw order of the loop: resample, then array
                for i, a in enumerate(arrays):
                    idx[i].append(_draw(rng, a))
            values[start:stop] = batched(*(np.take_along_axis(a[None], np.stack(ix), axis=1)
                                           for a, ix in zip(arrays, idx)))
    lo, hi = np.quantile(values, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def iqm_ci(x, **kwargs) -> Tuple[float, Tuple[float, float]]:
    """IQM and its stratified-bootstrap 95% CI."""
    return iqm(x), bootstrap_ci(iqm, x, **kwargs)


def probability_of_improvement_ci(x, y, **kwargs) -> Tuple[float, Tuple[float, float]]:
    """Probability that the first algorithm improves on the second, with its bootstrap 95% CI."""
    return probability_of_improvement(x, y), bootstrap_ci(probability_of_improvement, x, y, **kwargs)
