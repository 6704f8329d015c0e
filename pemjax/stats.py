"""Across-seed statistics: mean and a Student-t 95% confidence interval (``scipy.stats``)."""
from __future__ import annotations

import math
from typing import Tuple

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
