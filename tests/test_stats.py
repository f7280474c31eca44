"""Levene (centre stated) and Welch tests against scipy, NaN handling, per-phase comparison."""

import numpy as np
import pytest
from scipy import stats

from gelstream.analysis.stats import block_bootstrap, compare_phases, levene, mann_whitney, t_test
from gelstream.errors import ConfigError


def test_levene_default_is_the_median_centre_and_mean_is_the_option():
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 1, 40), rng.normal(0, 2.5, 35)
    r = levene(a, b, center="mean")
    ref = stats.levene(a, b, center="mean")
    assert r.center == "mean" and r.statistic == pytest.approx(ref.statistic) and r.p_value == pytest.approx(ref.pvalue)
    bf = levene(a, b)
    assert bf.center == "median" and bf.p_value == pytest.approx(stats.levene(a, b).pvalue)  # Brown-Forsythe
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
    assert lev.p_value == pytest.approx(stats.levene(a[20:40], b[20:40], center="median").pvalue)
    assert welch.p_value == pytest.approx(stats.ttest_ind(a[20:40], b[20:40], equal_var=False).pvalue)


def test_mann_whitney_matches_scipy():
    a, b = np.array([1.0, 2.0, 3.0, 4.0, 5.0]), np.array([6.0, 7.0, 8.0, 9.0, np.nan])
    r = mann_whitney(a, b)
    assert r.p_value == pytest.approx(stats.mannwhitneyu(a, b[:4], alternative="two-sided").pvalue)
    assert r.n_dropped == 1 and np.isnan(mann_whitney(np.ones(3), np.ones(3)).p_value)


def test_block_bootstrap_counts_runs_not_frames():
    # every run has its own offset; the conditions do not differ. Pooled frames (1000 per run) make a t-test
    # "significant"; resampling runs does not.
    rng = np.random.default_rng(3)
    runs_a = [rng.normal(rng.normal(0, 1), 0.1, 1000) for _ in range(5)]
    runs_b = [rng.normal(rng.normal(0, 1), 0.1, 1000) for _ in range(5)]
    pooled = t_test(np.concatenate(runs_a), np.concatenate(runs_b)).p_value
    bs = block_bootstrap(runs_a, runs_b, statistic="mean", n_boot=500)
    assert pooled < 1e-3 and bs.p_value > 0.05 and bs.ci_low < 0 < bs.ci_high
    # a real difference in variance shows up over runs
    big = [rng.normal(0, 3, 200) for _ in range(5)]
    small = [rng.normal(0, 1, 200) for _ in range(5)]
    v = block_bootstrap(small, big, statistic="var", n_boot=500)
    assert v.difference == pytest.approx(8, rel=0.2) and v.p_value <= 0.01
    assert np.isnan(block_bootstrap(small[:1], big).p_value)
    with pytest.raises(ConfigError, match="statistic"):
        block_bootstrap(small, big, statistic="median")
