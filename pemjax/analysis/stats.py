"""Across-seed statistics (Agarwal et al., 2021, "Deep RL at the edge of the statistical
precipice"): mean with a Student-t 95% CI (``scipy.stats``), the interquartile mean (IQM), the
probability of improvement of one algorithm over another, and stratified percentile-bootstrap CIs
for both.

Scores are ``[runs]`` (one task) or ``[runs, tasks]``; a stratified bootstrap resamples the runs of
each task independently, with replacement, and keeps the task structure. Every bootstrap is
seeded, so the same scores give the same interval.

Two groups of runs: the difference of their means with a Welch CI, the smallest difference a
Welch test would find with 80% power (``detectable_difference``) and the runs per group a target
CI half-width needs. Reliability across time (Chan et al., 2020, "Measuring the Reliability of
Reinforcement Learning Algorithms"), per run from its evaluation curve: dispersion (IQR of the
differences between evaluations), short-term risk (CVaR of the drops) and long-term risk (CVaR of
the drawdown from the best so far).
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


# ---- two-sample comparison with its power ---------------------------------------------------
def welch_df(sd_x: float, sd_y: float, n_x: int, n_y: int) -> float:
    """Welch-Satterthwaite degrees of freedom of the difference of two means."""
    vx, vy = sd_x ** 2 / n_x, sd_y ** 2 / n_y
    if vx + vy == 0:
        return float(n_x + n_y - 2)
    return (vx + vy) ** 2 / (vx ** 2 / (n_x - 1) + vy ** 2 / (n_y - 1))


def welch_diff_ci(x, y, level: float = 0.95) -> Tuple[float, Tuple[float, float]]:
    """``mean(x) - mean(y)`` and its Welch (unequal variances) two-sided CI."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.size < 2 or y.size < 2:
        raise ValueError(f"a Welch CI needs >= 2 values per group; got {x.size} and {y.size}")
    sx, sy = x.std(ddof=1), y.std(ddof=1)
    diff = float(x.mean() - y.mean())
    se = math.sqrt(sx ** 2 / x.size + sy ** 2 / y.size)
    half = float(stats.t.ppf(0.5 + level / 2, welch_df(sx, sy, x.size, y.size))) * se
    return diff, (diff - half, diff + half)


def detectable_difference(sd_x: float, sd_y: float, n_x: int, n_y: int, alpha: float = 0.05,
                          power: float = 0.8) -> float:
    """The smallest true difference of means that a two-sided Welch t-test at level ``alpha`` finds
    with probability ``power``, for groups of ``n_x`` / ``n_y`` runs with these standard deviations:
    the ``delta`` where the noncentral t (df from Welch-Satterthwaite, noncentrality ``delta / se``)
    puts ``power`` of its mass beyond the critical values."""
    from scipy.optimize import brentq

    se = math.sqrt(sd_x ** 2 / n_x + sd_y ** 2 / n_y)
    if se == 0:
        return 0.0
    df = welch_df(sd_x, sd_y, n_x, n_y)
    crit = stats.t.ppf(1 - alpha / 2, df)

    def missing_power(nc):
        far = stats.nct.cdf(-crit, df, nc)          # the opposite tail: scipy gives NaN where it is ~0
        return stats.nct.sf(crit, df, nc) + (far if np.isfinite(far) else 0.0) - power

    return float(brentq(missing_power, 0.0, crit + 10.0) * se)   # the power at crit + 10 is ~1


def seeds_for_half_width(sd: float, half_width: float, level: float = 0.95) -> int:
    """Runs per group for which the Welch CI of a difference of two means, both groups with
    standard deviation ``sd``, has a half-width of at most ``half_width`` (at the t critical value)."""
    for n in range(2, 100_000):
        if stats.t.ppf(0.5 + level / 2, 2 * n - 2) * sd * math.sqrt(2 / n) <= half_width:
            return n
    raise ValueError(f"no group size below 100,000 reaches a half-width of {half_width} at sd {sd}")


# ---- reliability across time (Chan et al., 2020, "Measuring the Reliability of RL Algorithms") -
def _curves(curve) -> np.ndarray:
    c = np.asarray(curve, np.float64)
    if c.ndim == 1:
        c = c[None]
    if c.ndim != 2 or c.shape[1] < 2:
        raise ValueError(f"curves must be [evals] or [runs, evals] with >= 2 evaluations; got shape {c.shape}")
    return c


def _cvar(x: np.ndarray, alpha: float, tail: str) -> float:
    """Mean of the values at or beyond the ``alpha`` (lower tail) / ``1 - alpha`` (upper tail)
    percentile (linear interpolation), i.e. the expected value of the worst ``alpha`` fraction."""
    if tail == "lower":
        return float(x[x <= np.percentile(x, 100 * alpha)].mean())
    return float(x[x >= np.percentile(x, 100 * (1 - alpha))].mean())


def dispersion_across_time(curve) -> np.ndarray:
    """Per run: the interquartile range of the detrended curve (the differences between
    consecutive evaluations). Larger = a noisier curve."""
    d = np.diff(_curves(curve), axis=1)
    q75, q25 = np.percentile(d, [75, 25], axis=1)
    return q75 - q25


def short_term_risk(curve, alpha: float = 0.05) -> np.ndarray:
    """Per run: the mean size of the worst ``alpha`` fraction of the drops between consecutive
    evaluations (minus the lower-tail CVaR of the differences). Larger = worse single drops."""
    return np.array([-_cvar(d, alpha, "lower") for d in np.diff(_curves(curve), axis=1)])


def long_term_risk(curve, alpha: float = 0.05) -> np.ndarray:
    """Per run: the upper-tail CVaR of the drawdown, the distance below the best evaluation so far.
    Larger = deeper or longer losses of what was learned."""
    c = _curves(curve)
    drawdown = np.maximum.accumulate(c, axis=1) - c
    return np.array([_cvar(d, alpha, "upper") for d in drawdown])


#: the reliability metrics by name, each ``curves [runs, evals] -> [runs]``, larger = less reliable
RELIABILITY = {"dispersion": dispersion_across_time, "short_term_risk": short_term_risk,
               "long_term_risk": long_term_risk}


def mean_difference(x, y) -> float:
    """``mean(x) - mean(y)`` (a statistic for ``bootstrap_ci``)."""
    return float(np.mean(x) - np.mean(y))
