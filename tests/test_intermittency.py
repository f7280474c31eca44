"""Correlation matrix of strain fields and its row kurtosis, against direct references."""

import numpy as np
import pytest
from scipy import stats

from gelstream.analysis.intermittency import CorrelationHistory, correlation_matrix, row_kurtosis
from gelstream.errors import ConfigError, InputError


def _fields(n, shape=(12, 14), seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=shape)
    out = []
    for i in range(n):
        out.append(base * np.cos(0.2 * i) + rng.normal(scale=0.5, size=shape) + 0.1 * i)
    return out


def test_row_kurtosis_is_pearson_non_excess():
    rng = np.random.default_rng(1)
    c = rng.standard_t(5, size=(6, 50))
    np.testing.assert_allclose(row_kurtosis(c), stats.kurtosis(c, axis=1, fisher=False, bias=True), rtol=1e-10)
    c[0, 3] = np.nan
    assert row_kurtosis(c[0]) == pytest.approx(stats.kurtosis(c[0][np.isfinite(c[0])], fisher=False))


def test_row_kurtosis_zero_variance_and_tiny_rows_are_nan():
    assert np.isnan(row_kurtosis(np.ones(10)))
    assert np.isnan(row_kurtosis(np.array([1.0])))
    assert np.isnan(row_kurtosis(np.full(5, np.nan)))


def test_correlation_matrix_matches_corrcoef():
    f = _fields(8)
    C = correlation_matrix(f)
    ref = np.corrcoef(np.stack([x.ravel() for x in f]))
    np.testing.assert_allclose(C, ref, atol=1e-6)


def test_incremental_equals_offline_and_live_row_is_causal():
    f = _fields(10)
    h = CorrelationHistory(history_frames=50)
    live = [h.add(x) for x in f]
    C, frames = h.matrix()
    ref = np.corrcoef(np.stack([x.ravel() for x in f]))
    np.testing.assert_allclose(C, ref, atol=1e-5)
    np.testing.assert_array_equal(frames, np.arange(10))
    for i in range(10):
        expect = stats.kurtosis(ref[i, : i + 1], fisher=False) if i >= 1 else np.nan
        if i >= 1:
            assert live[i] == pytest.approx(expect, rel=1e-4)
    assert np.isnan(live[0])  # a single frame: one entry, no variance
    k, _ = h.offline_kurtosis()
    np.testing.assert_allclose(k, stats.kurtosis(ref, axis=1, fisher=False), rtol=1e-4)


def test_bounded_history_keeps_the_latest_rows():
    f = _fields(12)
    h = CorrelationHistory(history_frames=4)
    for i, x in enumerate(f):
        h.add(x, frame=100 + i)
    C, frames = h.matrix()
    np.testing.assert_array_equal(frames, [108, 109, 110, 111])
    ref = np.corrcoef(np.stack([x.ravel() for x in f[-4:]]))
    np.testing.assert_allclose(C, ref, atol=1e-5)


def test_zero_variance_rows_give_nan_not_an_exception():
    f = _fields(4)
    h = CorrelationHistory(history_frames=10)
    h.add(f[0])
    assert np.isnan(h.add(np.full(f[0].shape, 3.0)))
    assert np.isnan(h.add(np.full(f[0].shape, np.nan)))
    k = h.add(f[1])
    C, _ = h.matrix()
    assert np.isnan(C[1]).all() and np.isnan(C[:, 2]).all()
    assert k == pytest.approx(1.0)  # row [c01, nan, nan, 1]: two finite values, whose m4/m2^2 is exactly 1
    assert h.n_zero_variance == 2


def test_common_mask_and_filled_entries():
    f = _fields(3)
    mask = np.zeros(f[0].shape, bool)
    mask[2:8, 3:10] = True
    g = [x.copy() for x in f]
    g[1][5, 5] = np.nan
    h = CorrelationHistory(history_frames=5, mask=mask)
    for x in g:
        h.add(x)
    assert h.n_filled == 1
    C, _ = h.matrix()
    a = np.stack([x[mask] for x in f])
    ref = np.corrcoef(a)
    np.testing.assert_allclose(C[0, 2], ref[0, 2], atol=1e-6)


def test_bad_arguments():
    with pytest.raises(ConfigError, match="history_frames"):
        CorrelationHistory(history_frames=1)
    h = CorrelationHistory()
    h.add(np.zeros((3, 3)) + np.arange(3))
    with pytest.raises(InputError, match="shape"):
        h.add(np.zeros((4, 4)))


def test_an_empty_common_mask_gives_nan_rows():
    h = CorrelationHistory(history_frames=3, mask=np.zeros((4, 4), bool))
    f = _fields(2, shape=(4, 4))
    assert np.isnan(h.add(f[0])) and np.isnan(h.add(f[1]))
    C, _ = h.matrix()
    assert np.isnan(C).all() and h.n_zero_variance == 2
    assert correlation_matrix([]).shape == (0, 0)


def test_pure_noise_kurtosis_grows_with_the_row_unless_the_snr_guard_rejects_it():
    # uncorrelated fields: a row is ~0 with a single 1 on the diagonal, so its kurtosis is ~ its length
    rng = np.random.default_rng(4)
    sd = 0.01
    h = CorrelationHistory(history_frames=300)
    ks = [h.add(rng.normal(scale=sd, size=(16, 16))) for _ in range(200)]
    assert ks[9] > 5 and ks[199] > 40 and ks[199] > 5 * ks[9]  # measured 7.5, 36, 57, 61 at rows 10, 50, 100, 200
    g = CorrelationHistory(history_frames=300)
    ks = [g.add(rng.normal(scale=sd, size=(16, 16)), noise_sd=sd, snr_min=2.0) for _ in range(50)]
    assert np.isnan(ks).all() and g.n_low_snr == 50 and g.n_zero_variance == 0
    # a field well above the noise passes, NaN noise is not checked
    base = rng.normal(scale=10 * sd, size=(16, 16))
    g.add(base, noise_sd=sd, snr_min=2.0)  # its row is only its diagonal: NaN, but it is kept
    assert np.isfinite(g.add(base + rng.normal(scale=sd, size=(16, 16)), noise_sd=sd, snr_min=2.0))
    assert np.isfinite(g.add(base, noise_sd=float("nan"), snr_min=2.0))
    assert g.n_low_snr == 50


def test_smooth_evolving_field_gives_low_kurtosis_and_one_jump_gives_a_burst():
    # a slowly rotating pattern decorrelates smoothly: kurtosis of full rows stays near that of a smooth ramp;
    # a configuration that jumps away once and back makes its row and column outliers
    y, x = np.mgrid[0:24, 0:24] / 24.0
    n = 40
    rng = np.random.default_rng(6)
    fields = [np.sin(2 * np.pi * (x * np.cos(0.005 * i) + y * np.sin(0.005 * i))) + 0.01 * rng.normal(size=x.shape)
              for i in range(n)]
    smooth = row_kurtosis(correlation_matrix(fields))
    jumped = list(fields)
    jumped[20] = np.cos(2 * np.pi * 3 * y)  # an unrelated configuration for one frame
    k = row_kurtosis(correlation_matrix(jumped))
    assert np.nanmax(smooth) < 4
    assert k[0] > 10 and k[20] > 10  # every other row now holds one outlier, and row 20 is all outliers but one
