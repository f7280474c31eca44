"""Nematic order of principal strain directions: exact angles, isotropy, the noise floor, conventions."""

import numpy as np
import pytest

from gelstream.analysis.order import nematic_order, principal_angle2, q_noise_floor, strain_order
from gelstream.analysis.strain import strain_field
from gelstream.errors import ConfigError
from gelstream.tests.strain_truth import CASES, affine_field, green_lagrange, rot


def _field_with_angle(theta, mag=0.01, shape=(10, 10)):
    # uniaxial strain of magnitude mag along theta: E = R diag(mag, 0) R^T
    R = rot(theta)
    E = R @ np.diag([mag, 0.0]) @ R.T
    return (np.full(shape, E[0, 0]), np.full(shape, E[1, 1]), np.full(shape, E[0, 1]))


@pytest.mark.parametrize("theta", [0.0, 0.3, -0.7, np.pi / 2 - 0.01, 1.2])
def test_principal_angle_recovers_the_axis(theta):
    exx, eyy, exy = _field_with_angle(theta)
    a2, aniso = principal_angle2(exx, eyy, exy)
    np.testing.assert_allclose(np.angle(np.exp(1j * (a2 - 2 * theta))), 0.0, atol=1e-12)
    np.testing.assert_allclose(aniso, 0.01, rtol=1e-12)
    o = nematic_order(exx, eyy, exy)
    assert o.q_abs == pytest.approx(1.0) and o.cos2theta == pytest.approx(1.0)
    assert np.angle(np.exp(2j * (o.theta_mean - theta))) == pytest.approx(0.0, abs=1e-12)


def test_atan2_not_ratio_at_exx_equal_eyy():
    # pure shear at 45 degrees: Exx = Eyy, the ratio 2Exy/(Exx-Eyy) is infinite
    o = nematic_order(np.zeros((4, 4)), np.zeros((4, 4)), np.full((4, 4), 0.01))
    assert o.q_abs == pytest.approx(1.0) and o.theta_mean == pytest.approx(np.pi / 4)


def test_uniaxial_exact_field_has_q_one():
    st = strain_field(affine_field(CASES["uniaxial"]))
    o = nematic_order(st.exx, st.eyy, st.exy)
    assert o.q_abs == pytest.approx(1.0) and o.n_no_direction == 0


def test_isotropic_exact_field_has_no_direction():
    st = strain_field(affine_field(CASES["isotropic"]))
    o = nematic_order(st.exx, st.eyy, st.exy, anisotropy_floor=1e-4)
    assert np.isnan(o.q_abs) and np.isnan(o.cos2theta) and o.n_directed == 0
    assert o.n_no_direction == st.exx.size
    # without the floor, roundoff directions would be random-looking but are excluded by aniso > 0 only
    E = green_lagrange(CASES["isotropic"])
    assert abs(E[0, 1]) < 1e-15


def test_isotropic_with_noise_sits_at_the_noise_floor():
    rng = np.random.default_rng(3)
    vals = []
    for _ in range(200):
        f = affine_field(CASES["isotropic"], n=24, noise_px=0.05, rng=rng)
        st = strain_field(f)
        vals.append(nematic_order(st.exx, st.eyy, st.exy, anisotropy_floor=1e-4))
    mean_q = np.mean([o.q_abs for o in vals])
    # measured ~0.83x the iid floor: gradients of white noise telescope, so their spatial mean (and |Q|)
    # is a little smaller than for independent directions
    floor = vals[0].q_abs_noise_floor
    assert 0.5 * floor < mean_q < 2 * floor


def test_noise_floor_formula_matches_random_angles():
    rng = np.random.default_rng(0)
    n = 400
    qs = [abs(np.exp(1j * rng.uniform(-np.pi, np.pi, n)).mean()) for _ in range(4000)]
    assert np.mean(qs) == pytest.approx(q_noise_floor(n), rel=0.03)
    assert np.isnan(q_noise_floor(0))


def test_the_three_metrics_against_independent_formulas():
    # directions spread around 0.4 rad: each metric written out from the paper's text, independently
    rng = np.random.default_rng(5)
    th = rng.normal(0.4, 0.3, size=(20, 20))
    exx, eyy, exy = (np.cos(2 * th) * 0.01, np.zeros_like(th), np.sin(2 * th) * 0.005)
    o = strain_order(exx, eyy, exy)
    two_tp = np.arctan2(2 * exy, exx - eyy).ravel()
    theta = two_tp - two_tp.mean()  # the paper: theta = 2 theta_p - <2 theta_p>
    assert o.cos2theta == pytest.approx(np.mean(np.cos(2 * theta)), rel=1e-12)
    assert o.q_abs == pytest.approx(np.hypot(np.mean(np.cos(2 * theta)), np.mean(np.sin(2 * theta))), rel=1e-12)
    assert o.nematic_order == pytest.approx(np.hypot(np.mean(np.cos(two_tp)), np.mean(np.sin(two_tp))), rel=1e-12)
    # the circular-mean alignment <cos 2(theta_p - theta_mean)> equals nematic_order identically (no 4th metric)
    assert np.mean(np.cos(two_tp - 2 * o.theta_mean)) == pytest.approx(o.nematic_order, rel=1e-12)
    ax = strain_order(exx, eyy, exy, convention="axis", axis_rad=0.0)
    assert ax.cos2theta == pytest.approx(np.mean(np.cos(two_tp)))
    with pytest.raises(ConfigError, match="convention"):
        strain_order(exx, eyy, exy, convention="circular")


def test_cos2theta_spans_minus_one_to_one_and_differs_from_q_abs():
    # half the windows along x (2 theta_p = 0), half at 45 degrees (2 theta_p = pi/2): <2 theta_p> = pi/4,
    # theta = -+pi/4, cos 2 theta = 0 everywhere -> C = 0 while |Q| of e^{i 2 theta} = |<e^{-+i pi/2}>| = 0 too;
    # with directions at 0 and 90 degrees (2 theta_p = 0 and pi): <2 theta_p> = pi/2, theta = -+pi/2, C = -1, q = 1
    e0 = _field_with_angle(0.0, shape=(4, 4))
    e90 = _field_with_angle(np.pi / 2 - 1e-9, shape=(4, 4))
    cat = [np.concatenate([a, b]) for a, b in zip(e0, e90, strict=True)]
    o = strain_order(*cat)
    assert o.cos2theta == pytest.approx(-1.0, abs=1e-6) and o.q_abs == pytest.approx(1.0, abs=1e-6)
    assert o.nematic_order == pytest.approx(0.0, abs=1e-6)  # two perpendicular axes: no nematic order


def test_cos2theta_of_a_field_along_y_jumps_with_the_atan2_cut():
    # axes along y: 2 theta_p = +-pi by the sign of a tiny Exy. The arithmetic mean lands between, so C(t) moves
    # with the split: 50/50 -> +1, 70/30 -> cos(0.8 pi) = -0.81. nematic_order stays 1.
    n = 100
    exx, eyy = np.zeros(n), np.full(n, 0.01)
    for frac, c_expect in ((0.5, 1.0), (0.7, np.cos(0.8 * np.pi))):
        exy = np.where(np.arange(n) < frac * n, 1e-9, -1e-9)
        o = strain_order(exx, eyy, exy)
        assert o.cos2theta == pytest.approx(c_expect, abs=1e-6)
        assert o.nematic_order == pytest.approx(1.0, abs=1e-6) and o.q_abs == pytest.approx(1.0, abs=1e-6)


def test_weighted_variant_and_mask_and_all_nan():
    exx, eyy, exy = _field_with_angle(0.0, shape=(2, 2))
    exx = exx.copy()
    exy = exy.copy()
    exx[0, 0], exy[0, 0] = 0.0, 0.1  # one strong window at 45 degrees
    o = nematic_order(exx, eyy, exy)
    assert o.nematic_order_weighted != o.nematic_order
    m = np.ones((2, 2), bool)
    m[0, 0] = False
    assert nematic_order(exx, eyy, exy, mask=m).q_abs == pytest.approx(1.0)
    nan = np.full((3, 3), np.nan)
    r = nematic_order(nan, nan, nan)
    assert np.isnan(r.q_abs) and r.n_directed == 0 and r.n_no_direction == 0
    empty = nematic_order(exx, eyy, exy, mask=np.zeros((2, 2), bool))
    assert np.isnan(empty.q_abs) and empty.n_no_direction == 0
