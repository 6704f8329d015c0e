"""Across-seed statistics against textbook values and a direct computation."""
import math

import numpy as np
import pytest

from pemjax.analysis.stats import mean_ci95, t_critical_95


@pytest.mark.parametrize("df,table", [(1, 12.706), (2, 4.303), (3, 3.182), (4, 2.776), (7, 2.365), (30, 2.042),
                                      (120, 1.980)])
def test_t_critical_values_match_the_standard_table(df, table):
    assert t_critical_95(df) == pytest.approx(table, abs=5e-4)


def test_t_critical_tends_to_the_normal_quantile_and_rejects_no_dof():
    assert t_critical_95(10 ** 6) == pytest.approx(1.95996, abs=1e-4)
    assert math.isnan(t_critical_95(0))


def test_mean_ci95_is_t_times_standard_error():
    x = np.array([[1.0, -2.0], [2.0, -1.0], [4.0, 0.0], [7.0, 3.0]])   # 4 seeds x 2 evaluations
    mean, ci = mean_ci95(x, axis=0)
    np.testing.assert_allclose(mean, [3.5, 0.0])
    sem = np.array([np.std(x[:, j], ddof=1) / 2.0 for j in range(2)])
    np.testing.assert_allclose(ci, 3.182446305 * sem, rtol=1e-8)   # t_{0.975, 3}
    m1, c1 = mean_ci95(np.array([5.0]))
    assert m1 == 5.0 and c1 == 0.0   # one seed: no interval


def test_iqm_is_the_mean_of_the_middle_half():
    from pemjax.analysis.stats import iqm
    assert iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(np.mean([3, 4, 5, 6]))   # 8 runs: drop 2 each side
    assert iqm([[1, 10], [2, 20], [3, 30], [4, 40]]) == pytest.approx(np.mean([3, 4, 10, 20]))  # runs x tasks pooled


def test_probability_of_improvement_counts_pairs_and_ties():
    from pemjax.analysis.stats import probability_of_improvement as poi
    # pairs (x, y): (2,1) win, (2,4) loss, (3,1) win, (3,4) loss -> 0.5
    assert poi([2, 3], [1, 4]) == pytest.approx(0.5)
    assert poi([5, 6], [1, 2]) == 1.0 and poi([1, 2], [5, 6]) == 0.0
    assert poi([1, 2], [1, 2]) == pytest.approx(0.5)          # ties count one half
    # two tasks: averaged over tasks (task 0: always better, task 1: never)
    assert poi([[5, 0], [6, 0]], [[1, 1], [2, 1]]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="same tasks"):
        poi(np.zeros((3, 2)), np.zeros((3, 1)))


def test_bootstrap_cis_are_seeded_contain_the_estimate_and_collapse_for_constants():
    from pemjax.analysis.stats import iqm, iqm_ci, probability_of_improvement_ci
    rng = np.random.default_rng(0)
    x, y = rng.normal(1.0, 1.0, 8), rng.normal(0.0, 1.0, 8)
    est, (lo, hi) = iqm_ci(x)
    assert lo <= est <= hi and est == iqm(x)
    assert iqm_ci(x) == iqm_ci(x)                          # seeded: the same interval
    p, (plo, phi) = probability_of_improvement_ci(x, y)
    assert 0 <= plo <= p <= phi <= 1
    # runs that are all equal: every resample is the same, a zero-width interval
    assert iqm_ci(np.full(6, 3.0)) == (3.0, (3.0, 3.0))
    # stratified over tasks: a second, constant task cannot widen the first one's interval beyond
    # what its own resamples allow (pooled IQM of [x, 0])
    two = np.stack([x, np.zeros(8)], axis=1)
    _, (lo2, hi2) = iqm_ci(two)
    assert lo2 <= iqm(two) <= hi2


def _exact_bootstrap_quantiles(statistic, arrays, qs=(0.025, 0.975)):
    """The bootstrap distribution by enumeration: every stratified resample (each task's runs drawn
    with replacement, independently per array and task) is equally likely. Returns the quantiles
    at ``qs`` and, for each, the distance of ``q`` from the nearest jump of the distribution's CDF."""
    import itertools

    arrays = [np.asarray(a, float).reshape(len(a), -1) for a in arrays]
    axes = [itertools.product(range(a.shape[0]), repeat=a.shape[0]) for a in arrays for _ in range(a.shape[1])]
    values = []
    for picks in itertools.product(*[list(ax) for ax in axes]):
        it, resampled = iter(picks), []
        for a in arrays:
            resampled.append(np.stack([a[list(next(it)), t] for t in range(a.shape[1])], axis=1))
        values.append(statistic(*resampled))
    atoms, counts = np.unique(np.round(values, 12), return_counts=True)
    cdf = np.cumsum(counts) / len(values)
    out = []
    for q in qs:
        i = int(np.searchsorted(cdf, q))                     # the atom that holds quantile q
        out.append((float(atoms[i]), float(min(abs(cdf[i] - q), abs(q - (cdf[i - 1] if i else 0.0))))))
    return out


@pytest.mark.parametrize("case", ["iqm one task", "iqm two tasks", "poi one task", "poi two tasks"])
def test_bootstrap_cis_equal_the_enumerated_bootstrap_distribution(case):
    """The percentile CIs of ``iqm_ci`` / ``probability_of_improvement_ci`` against the exact
    bootstrap distribution, enumerated over every resample of small score sets (chosen so that
    2.5% and 97.5% fall well inside one atom of it: the sampled quantile is then that atom)."""
    from pemjax.analysis.stats import iqm, iqm_ci, probability_of_improvement, probability_of_improvement_ci

    x1, y1 = [0.0, 1.0, 3.0, 7.0], [16.0, 12.0, 15.0]
    x2, y2 = [[17.0, 15.0], [22.0, 2.0], [27.0, 13.0]], [[13.0, 28.0], [1.0, 12.0]]
    px1, ix2 = [19.0, 0.0, 3.0, 9.0], [[0.0, 10.0], [1.0, 13.0], [4.0, 11.0]]
    if case == "iqm one task":
        stat, arrays, ci = iqm, [x1], lambda **k: iqm_ci(x1, **k)[1]
    elif case == "iqm two tasks":
        stat, arrays, ci = iqm, [ix2], lambda **k: iqm_ci(ix2, **k)[1]
    elif case == "poi one task":
        stat, arrays = probability_of_improvement, [px1, y1]
        ci = lambda **k: probability_of_improvement_ci(px1, y1, **k)[1]        # noqa: E731
    else:
        stat, arrays = probability_of_improvement, [x2, y2]
        ci = lambda **k: probability_of_improvement_ci(x2, y2, **k)[1]         # noqa: E731
    (lo, m_lo), (hi, m_hi) = _exact_bootstrap_quantiles(stat, arrays)
    # 2e4 resamples: the sampled CDF is within ~1.1e-3 (one sd) of the exact one, the margin > 1e-2
    assert min(m_lo, m_hi) > 0.01, "a quantile sits at a jump of the CDF: pick other scores"
    assert lo < hi
    got = ci(n_boot=20_000, seed=3)
    assert got == pytest.approx((lo, hi), abs=1e-9)


@pytest.mark.parametrize("tasks", [1, 3])
def test_vectorized_bootstraps_equal_the_one_by_one_loop(tasks, monkeypatch):
    """``iqm`` and ``probability_of_improvement`` are bootstrapped on blocks of resamples; any other
    statistic (here the same functions behind a lambda) one resample at a time. Same draws, same
    values: the intervals are equal exactly, also when the blocks do not divide ``n_boot``."""
    from pemjax.analysis import stats as st
    rng = np.random.default_rng(7)
    x, y = rng.normal(size=(7, tasks)).round(1), rng.normal(size=(5, tasks)).round(1)   # rounding: ties
    loop_iqm = st.bootstrap_ci(lambda a: st.iqm(a), x, n_boot=301, seed=5)
    loop_poi = st.bootstrap_ci(lambda a, b: st.probability_of_improvement(a, b), x, y, n_boot=301, seed=5)
    assert st.bootstrap_ci(st.iqm, x, n_boot=301, seed=5) == loop_iqm
    assert st.bootstrap_ci(st.probability_of_improvement, x, y, n_boot=301, seed=5) == loop_poi
    monkeypatch.setattr(st, "_BLOCK_ENTRIES", 7 * 7 * tasks * 40)   # blocks of 280 (iqm), 56 or 18 (poi): remainders
    assert st.bootstrap_ci(st.iqm, x, n_boot=301, seed=5) == loop_iqm
    assert st.bootstrap_ci(st.probability_of_improvement, x, y, n_boot=301, seed=5) == loop_poi
    with pytest.raises(ValueError, match="n_boot must be >= 1"):
        st.bootstrap_ci(st.iqm, x, n_boot=0)


def test_welch_ci_matches_scipys_welch_test():
    from scipy import stats as S

    from pemjax.analysis.stats import welch_diff_ci
    rng = np.random.default_rng(4)
    x, y = rng.normal(-80, 5, size=8), rng.normal(-82, 3, size=11)
    diff, (lo, hi) = welch_diff_ci(x, y)
    ref = S.ttest_ind(x, y, equal_var=False).confidence_interval(0.95)
    assert diff == pytest.approx(x.mean() - y.mean())
    assert (lo, hi) == pytest.approx((ref.low, ref.high), rel=1e-10)
    with pytest.raises(ValueError, match=">= 2 values"):
        welch_diff_ci(x[:1], y)


def test_detectable_difference_has_the_power_it_claims():
    """At the returned difference, simulated Welch tests (numpy draws, scipy's test) reject in 80%
    of trials; with many runs it tends to (z_0.975 + z_0.8) x se; zero spread needs no difference."""
    from scipy import stats as S

    from pemjax.analysis.stats import detectable_difference
    n_x, n_y, sd_x, sd_y = 8, 8, 5.0, 4.0
    delta = detectable_difference(sd_x, sd_y, n_x, n_y)
    rng = np.random.default_rng(0)
    trials = 20_000
    x = rng.normal(delta, sd_x, size=(trials, n_x))
    y = rng.normal(0.0, sd_y, size=(trials, n_y))
    power = np.mean(S.ttest_ind(x, y, axis=1, equal_var=False).pvalue < 0.05)
    assert power == pytest.approx(0.8, abs=0.012)
    se = math.sqrt(2 * 3.0 ** 2 / 5000)
    assert detectable_difference(3.0, 3.0, 5000, 5000) == pytest.approx((1.959964 + 0.841621) * se, rel=1e-3)
    assert detectable_difference(0.0, 0.0, 4, 4) == 0.0


def test_seeds_for_half_width_is_the_smallest_group_that_reaches_it():
    from scipy import stats as S

    from pemjax.analysis.stats import seeds_for_half_width
    half = lambda n, sd: S.t.ppf(0.975, 2 * n - 2) * sd * math.sqrt(2 / n)
    n = seeds_for_half_width(5.5, 1.9)
    assert half(n, 5.5) <= 1.9 < half(n - 1, 5.5)
    assert seeds_for_half_width(1.0, 100.0) == 2


def test_reliability_metrics_by_hand():
    """Chan et al.'s dispersion across time (IQR of the differences), short-term risk (CVaR of the
    drops) and long-term risk (CVaR of the drawdown), on curves worked out by hand."""
    from pemjax.analysis.stats import RELIABILITY, dispersion_across_time, long_term_risk, short_term_risk
    curve = np.array([0.0, 2.0, 1.0, 4.0, 3.0, 5.0])
    # differences [2, -1, 3, -1, 2]: sorted [-1, -1, 2, 2, 3], quartiles -1 and 2
    assert dispersion_across_time(curve).tolist() == [3.0]
    # 5th percentile -1: the worst drops are the two -1s
    assert short_term_risk(curve).tolist() == [1.0]
    # median 2: the differences <= 2 are -1, -1, 2, 2 (mean 0.5)
    assert short_term_risk(curve, alpha=0.5).tolist() == [-0.5]
    # running best [0, 2, 2, 4, 4, 5], drawdown [0, 0, 1, 0, 1, 0]: the worst tail is the two 1s
    assert long_term_risk(curve).tolist() == [1.0]
    assert long_term_risk(curve, alpha=0.5) == pytest.approx([1 / 3])   # median 0: every drawdown
    # a steadily rising run: no dispersion, no drawdown, its "drops" are gains
    rising = np.array([[0.0, 1.0, 2.0, 3.0], [0.0, 2.0, 1.0, 4.0]])
    assert dispersion_across_time(rising)[0] == 0.0 and long_term_risk(rising)[0] == 0.0
    assert short_term_risk(rising)[0] == -1.0
    assert [len(f(rising)) for f in RELIABILITY.values()] == [2, 2, 2]
    with pytest.raises(ValueError, match=">= 2 evaluations"):
        dispersion_across_time(np.zeros((3, 1)))
