"""Nematic order of principal strain directions: exact angles, isotropy, the noise floor, conventions."""

import numpy as np
import pytest

from gelstream.analysis.order import nematic_order, principal_angle2, q_noise_floor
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


def test_circular_alignment_equals_q_abs_identity_and_conventions():
    rng = np.random.default_rng(5)
    th = rng.normal(0.4, 0.3, size=(20, 20))
    exx, eyy, exy = (np.cos(2 * th) * 0.01, np.zeros_like(th), np.sin(2 * th) * 0.005)
    o = nematic_order(exx, eyy, exy)
    assert o.cos2theta == pytest.approx(o.q_abs, rel=1e-12)
    a2, _ = principal_angle2(exx, eyy, exy)
    p = nematic_order(exx, eyy, exy, convention="paper")
    assert p.cos2theta == pytest.approx(np.mean(np.cos(2 * (a2 - a2.mean()))))
    ax = nematic_order(exx, eyy, exy, convention="axis", axis_rad=0.0)
    assert ax.cos2theta == pytest.approx(np.mean(np.cos(a2)))
    with pytest.raises(ConfigError, match="convention"):
        nematic_order(exx, eyy, exy, convention="ratio")


def test_weighted_variant_and_mask_and_all_nan():
    exx, eyy, exy = _field_with_angle(0.0, shape=(2, 2))
    exx = exx.copy()
    exy = exy.copy()
    exx[0, 0], exy[0, 0] = 0.0, 0.1  # one strong window at 45 degrees
    o = nematic_order(exx, eyy, exy)
    assert o.q_abs_weighted > o.q_abs or o.q_abs_weighted != o.q_abs
    m = np.ones((2, 2), bool)
    m[0, 0] = False
    assert nematic_order(exx, eyy, exy, mask=m).q_abs == pytest.approx(1.0)
    nan = np.full((3, 3), np.nan)
    r = nematic_order(nan, nan, nan)
    assert np.isnan(r.q_abs) and r.n_directed == 0 and r.n_no_direction == 0
    empty = nematic_order(exx, eyy, exy, mask=np.zeros((2, 2), bool))
    assert np.isnan(empty.q_abs) and empty.n_no_direction == 0
