"""Sub-pixel peak fits on analytic peaks, and peak locking of the full engine on known shifts."""

import numpy as np
import pytest

from gelstream.analysis import piv
from gelstream.analysis import synthetic_images as si
from gelstream.analysis.piv_subpixel import SUBPIXEL_METHODS, find_peaks


def gaussian_planes(dys, dxs, w=32, sy=1.4, sx=1.4, rho=0.0):
    yy, xx = np.mgrid[0:w, 0:w] - w // 2
    out = []
    for dy, dx in zip(dys, dxs, strict=True):
        y, x = yy - dy, xx - dx
        q = (x / sx) ** 2 + (y / sy) ** 2 - 2 * rho * x * y / (sx * sy)
        out.append(np.exp(-q / (2 * (1 - rho**2))))
    return np.array(out, np.float32)


@pytest.mark.parametrize("method", SUBPIXEL_METHODS)
def test_fits_locate_gaussian_peaks(method):
    rng = np.random.default_rng(0)
    dy = rng.uniform(-5, 5, 200)
    dx = rng.uniform(-5, 5, 200)
    pk = find_peaks(gaussian_planes(dy, dx), subpixel=method, unbias=False)
    err = np.hypot(pk.dy - dy, pk.dx - dx)
    bound = {"gauss3": 1e-4, "gauss2d": 1e-4, "parabolic": 0.1, "parabolic2d": 0.1}[method]
    assert err.max() < bound


def test_gauss2d_handles_a_tilted_elongated_peak_better_than_gauss3():
    rng = np.random.default_rng(1)
    dy = rng.uniform(-0.5, 0.5, 100)
    dx = rng.uniform(-0.5, 0.5, 100)
    planes = gaussian_planes(dy, dx, sy=1.0, sx=1.8, rho=0.5)
    e3 = find_peaks(planes.copy(), subpixel="gauss3", unbias=False)
    e2 = find_peaks(planes.copy(), subpixel="gauss2d", unbias=False)
    err3 = np.hypot(e3.dy - dy, e3.dx - dx).max()
    err2 = np.hypot(e2.dy - dy, e2.dx - dx).max()
    assert err2 < 1e-4 < err3


def test_peak_ratio_and_edge_flag():
    planes = gaussian_planes([0.0, 15.0], [0.0, 0.0])
    planes[0] += 0.5 * gaussian_planes([8.0], [8.0])[0]
    pk = find_peaks(planes)
    assert pk.height[0] / pk.second[0] == pytest.approx(2.0, rel=0.01)
    assert not pk.at_edge[0] and pk.at_edge[1]


@pytest.mark.parametrize(("preset", "bound"), [("fast", 0.03), ("balanced", 0.01), ("accurate", 0.01)])
def test_peak_locking_bias(preset, bound):
    """Mean error against the fractional part of the shift (peak locking), particle images.

    With window deformation the last residual is ~0, so the fit's locking vanishes (<= 0.01 px);
    ``fast`` only offsets windows by whole pixels, so a residual up to 0.5 px is fitted (<= 0.03 px).
    """
    biases = []
    for frac in (0.1, 0.25, 0.4, 0.6, 0.75, 0.9):
        p = si.particle_pair((256, 256), si.uniform_field(2 + frac, -1 - frac), seed=int(frac * 100))
        r = piv(p.frame_a, p.frame_b, preset=preset)
        biases += [np.mean(r.u[r.valid]) - (2 + frac), np.mean(r.v[r.valid]) + (1 + frac)]
    assert np.max(np.abs(biases)) <= bound, np.round(biases, 4)
