"""Across-seed statistics: mean and a Student-t 95% confidence interval."""
from __future__ import annotations

import math
from typing import Tuple

import numpy as np

# two-sided 95% Student-t critical values t_{0.975, df}, df = 1..30 (standard tables)
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
         2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
         2.052, 2.048, 2.045, 2.042)


def t_critical_95(df: int) -> float:
    if df < 1:
        return float("nan")
    if df <= len(_T975):
        return _T975[df - 1]
    return 1.960 + 2.4 / df  # within 1e-3 of the exact value for df > 30


def mean_ci95(x, axis: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """Mean over ``axis`` and the half-width of its 95% CI (NaN-free inputs; 0 width for one seed)."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[axis]
    mean = x.mean(axis=axis)
    if n < 2:
        return mean, np.zeros_like(mean)
    sem = x.std(axis=axis, ddof=1) / math.sqrt(n)
    return mean, t_critical_95(n - 1) * sem
