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
