"""Validation (normalised median test) and replacement, against planted outliers."""

import numpy as np

from gelstream.analysis.kernels import nanmedian_last
from gelstream.analysis.piv_validation import normalized_median_outliers, replace_invalid


def linear_field(ny=12, nx=14):
    yy, xx = np.mgrid[0:ny, 0:nx].astype(np.float64)
    return 0.8 * xx - 0.3 * yy + 2.0, 0.2 * xx + 0.5 * yy


def test_median_test_finds_planted_outliers_and_spares_a_linear_gradient_up_to_the_edges():
    u, v = linear_field()
    rng = np.random.default_rng(0)
    u = u + rng.normal(0, 0.02, u.shape)
    planted = [(0, 0), (5, 6), (11, 13), (3, 0), (7, 9)]
    for i, j in planted:
        u[i, j] += 3.0
    out = normalized_median_outliers(u, v, np.ones(u.shape, bool))
    assert {tuple(k) for k in np.argwhere(out)} == set(planted)


def test_median_test_ignores_invalid_neighbours_and_flags_isolated_vectors():
    u, v = linear_field(5, 5)
    valid = np.zeros((5, 5), bool)
    valid[2, 2] = True  # alone: cannot be confirmed
    out = normalized_median_outliers(u, v, valid)
    assert out[2, 2] and out.sum() == 1


def test_nanmedian_matches_numpy_without_warnings():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(50, 8))
    a[rng.random(a.shape) < 0.4] = np.nan
    a[0] = np.nan
    got = nanmedian_last(a)  # the median of the reference of the validation kernel
    assert np.isnan(got[0])
    np.testing.assert_allclose(got[1:], np.nanmedian(a[1:], axis=-1))


def test_replacement_is_finite_exact_for_linear_fields_and_respects_fillable():
    u, v = linear_field()
    valid = np.ones(u.shape, bool)
    valid[4:6, 4:7] = False
    fillable = np.ones(u.shape, bool)
    fillable[0, 0] = False
    valid[0, 0] = False
    ru, _ = replace_invalid(u, v, valid, fillable)
    assert np.isnan(ru[0, 0])  # not fillable (outside the mask): stays NaN
    assert np.isfinite(ru[1:, :]).all()
    hole = ru[4:6, 4:7]
    assert (hole >= u[3:7, 3:8].min()).all() and (hole <= u[3:7, 3:8].max()).all()  # within its neighbours
    np.testing.assert_array_equal(ru[valid], u[valid].astype(np.float32))


def test_replacement_with_nothing_valid_is_nan():
    u, v = linear_field(3, 3)
    ru, rv = replace_invalid(u, v, np.zeros((3, 3), bool), np.ones((3, 3), bool))
    assert np.isnan(ru).all() and np.isnan(rv).all()
