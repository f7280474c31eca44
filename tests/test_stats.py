"""Levene (centre stated) and Welch tests against scipy, NaN handling, per-phase comparison."""

import numpy as np
import pytest
from scipy import stats

from gelstream.analysis.stats import compare_phases, levene, t_test
from gelstream.errors import ConfigError


def test_levene_default_is_the_original_mean_centre():
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 1, 40), rng.normal(0, 2.5, 35)
    r = levene(a, b)
    ref = stats.levene(a, b, center="mean")
    assert r.center == "mean" and r.statistic == pytest.approx(ref.statistic) and r.p_value == pytest.approx(ref.pvalue)
    bf = levene(a, b, center="median")
    assert bf.p_value == pytest.approx(stats.levene(a, b).pvalue)  # scipy's default: Brown-Forsythe
    with pytest.raises(ConfigError, match="center"):
        levene(a, b, center="mode")


def test_welch_t_test_matches_scipy_and_drops_nans():
    rng = np.random.default_rng(1)
    a, b = rng.normal(0, 1, 30), rng.normal(0.8, 3, 50)
    a2 = np.append(a, [np.nan, np.inf])
    r = t_test(a2, b)
    ref = stats.ttest_ind(a, b, equal_var=False)
    assert r.test == "welch_t" and r.p_value == pytest.approx(ref.pvalue) and r.n_dropped == 2
    s = t_test(a, b, equal_var=True)
    assert s.test == "student_t" and s.p_value == pytest.approx(stats.ttest_ind(a, b).pvalue)


def test_degenerate_samples_give_nan():
    assert np.isnan(levene([1.0], [1.0, 2.0]).p_value)
    assert np.isnan(t_test(np.ones(5), np.ones(4)).p_value)
    assert np.isnan(t_test([], []).statistic)


def test_compare_phases():
    rng = np.random.default_rng(2)
    a, b = rng.normal(0, 1, 60), rng.normal(0, 3, 60)
    pa = np.repeat([0, 1, 2], 20)
    pb = np.repeat([0, 1, -1], 20)
    out = compare_phases(a, pa, b, pb)
    assert set(out) == {0, 1}
    lev, welch = out[1]
    assert lev.p_value == pytest.approx(stats.levene(a[20:40], b[20:40], center="mean").pvalue)
    assert welch.p_value == pytest.approx(stats.ttest_ind(a[20:40], b[20:40], equal_var=False).pvalue)
