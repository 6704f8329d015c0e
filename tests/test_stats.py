"""Across-seed statistics against textbook values and a direct computation."""
import math

import numpy as np
import pytest

from pemjax.stats import mean_ci95, t_critical_95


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
    from pemjax.stats import iqm
    assert iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(np.mean([3, 4, 5, 6]))   # 8 runs: drop 2 each side
    assert iqm([[1, 10], [2, 20], [3, 30], [4, 40]]) == pytest.approx(np.mean([3, 4, 10, 20]))  # runs x tasks pooled


def test_probability_of_improvement_counts_pairs_and_ties():
    from pemjax.stats import probability_of_improvement as poi
    # pairs (x, y): (2,1) win, (2,4) loss, (3,1) win, (3,4) loss -> 0.5
    assert poi([2, 3], [1, 4]) == pytest.approx(0.5)
    assert poi([5, 6], [1, 2]) == 1.0 and poi([1, 2], [5, 6]) == 0.0
    assert poi([1, 2], [1, 2]) == pytest.approx(0.5)          # ties count one half
    # two tasks: averaged over tasks (task 0: always better, task 1: never)
    assert poi([[5, 0], [6, 0]], [[1, 1], [2, 1]]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="same tasks"):
        poi(np.zeros((3, 2)), np.zeros((3, 1)))


def test_bootstrap_cis_are_seeded_contain_the_estimate_and_collapse_for_constants():
    from pemjax.stats import iqm, iqm_ci, probability_of_improvement_ci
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
