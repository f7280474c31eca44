"""PIV noise from median-test residuals, the strain noise it implies, and the anisotropy floor it sets."""

import numpy as np
import pytest

from gelstream.analysis.noise import (
    anisotropy_floor,
    gradient_noise_sd,
    hencky_step_noise_sd,
    median_residuals,
    piv_noise_px,
)
from gelstream.analysis.order import strain_order
from gelstream.analysis.strain import strain_field
from gelstream.errors import ConfigError
from gelstream.tests.strain_truth import CASES, affine_field


@pytest.mark.parametrize("sigma", [0.02, 0.1])
def test_noise_on_a_linear_flow_is_read_back(sigma):
    # an affine contraction leaves no median-test residual: what is read is the added white noise
    rng = np.random.default_rng(1)
    f = affine_field(CASES["uniaxial"], n=48, noise_px=sigma, rng=rng)
    assert piv_noise_px(f.u, f.v, f.valid) == pytest.approx(sigma, rel=0.08)
    clean = affine_field(CASES["uniaxial"], n=48)
    assert piv_noise_px(clean.u, clean.v) < 1e-9


def test_gradient_noise_formula_matches_the_plane_fit():
    rng = np.random.default_rng(2)
    sig, h, k = 0.05, 16.0, 3
    sd = []
    for _ in range(20):
        f = affine_field(CASES["isotropic"], n=32, spacing=h, noise_px=sig, rng=rng)
        st = strain_field(f, k=k)
        sd.append(np.nanstd(st.ux[2:-2, 2:-2]))
    assert np.mean(sd) == pytest.approx(gradient_noise_sd(sig, h, k), rel=0.1)
    assert hencky_step_noise_sd(sig, h, k) == pytest.approx(0.5 * np.sqrt(2) * gradient_noise_sd(sig, h, k))


def test_floor_excludes_most_pure_noise_windows_and_keeps_real_anisotropy():
    rng = np.random.default_rng(3)
    sig, h = 0.05, 16.0
    f = affine_field(CASES["isotropic"], n=40, spacing=h, noise_px=sig, rng=rng)
    st = strain_field(f)
    floor = anisotropy_floor(piv_noise_px(f.u, f.v), h, 3, n_sd=2.0)
    o = strain_order(st.exx, st.eyy, st.exy, anisotropy_floor=floor)
    # Rayleigh: 1 - exp(-2) = 86 % of pure-noise windows below 2 scales (neighbouring fits are correlated: wide band)
    frac = o.n_no_direction / (o.n_no_direction + o.n_directed)
    assert 0.7 < frac < 0.97
    # the old absolute floor (1e-4) excluded none of them
    assert strain_order(st.exx, st.eyy, st.exy, anisotropy_floor=1e-4).n_no_direction < 0.05 * st.exx.size
    g = affine_field(CASES["uniaxial"], n=40, spacing=h, noise_px=sig, rng=rng)  # 3 % uniaxial >> floor
    sg = strain_field(g)
    og = strain_order(sg.exx, sg.eyy, sg.exy, anisotropy_floor=floor)
    assert og.n_no_direction == 0 and og.nematic_order > 0.99


def test_residuals_ignore_invalid_vectors_and_bad_parameters_are_named():
    u = np.zeros((5, 5))
    valid = np.ones((5, 5), bool)
    u[2, 2] = 100.0
    valid[2, 2] = False  # an outlier the validation rejected contributes nothing
    r = median_residuals(u, valid)
    assert np.isnan(r[2, 2]) and np.nanmax(np.abs(r)) == 0
    assert np.isnan(piv_noise_px(np.zeros((1, 3)), np.zeros((1, 3))))  # too few neighbours: unknown
    with pytest.raises(ConfigError, match="spacing_px"):
        gradient_noise_sd(0.1, 0.0, 3)
    with pytest.raises(ConfigError, match="anisotropy_floor_noise_sd"):
        anisotropy_floor(0.1, 16.0, 3, n_sd=-1)
