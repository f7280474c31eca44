"""The batched window correlation against a direct per-window computation."""

import numpy as np
import pytest

from gelstream.analysis.kernels import piv_window_zncc_reference
from gelstream.analysis.piv_correlation import correlate_windows, make_grid, offset_corners


def _direct(a, b, grid):
    """Circular correlation of each mean-free window pair, zero lag at w//2, by explicit shifts (float64)."""
    w = grid.window
    planes, norms = [], []
    for i in range(grid.ny):
        for j in range(grid.nx):
            r, c = grid.oy + i * grid.step, grid.ox + j * grid.step
            wa = a[r : r + w, c : c + w].astype(np.float64)
            wb = b[r : r + w, c : c + w].astype(np.float64)
            wa, wb = wa - wa.mean(), wb - wb.mean()
            plane = np.empty((w, w))
            for dy in range(-(w // 2), w - w // 2):
                for dx in range(-(w // 2), w - w // 2):
                    plane[w // 2 + dy, w // 2 + dx] = np.sum(wa * np.roll(wb, (-dy, -dx), axis=(0, 1)))
            planes.append(plane)
            norms.append(np.sqrt((wa**2).sum() * (wb**2).sum()))
    return np.array(planes), np.array(norms)


@pytest.mark.parametrize("offset", [0.0, 30000.0])
@pytest.mark.parametrize(("window", "step"), [(16, 8), (16, 16), (12, 5)])
def test_correlation_matches_the_direct_computation_whatever_the_frame_offset(window, step, offset):
    rng = np.random.default_rng(3)
    a = (rng.random((40, 44)) * 100 + offset).astype(np.float32)
    b = (np.roll(a, (1, -2), axis=(0, 1)) + rng.normal(0, 3, a.shape)).astype(np.float32)
    grid = make_grid(a.shape, window, step)
    corr, norm = correlate_windows(a, b, grid)
    ref, ref_norm = _direct(a, b, grid)
    scale = np.abs(ref).max(axis=(1, 2), keepdims=True)
    assert np.abs(corr - ref).max() / scale.min() < (1e-5 if offset == 0 else 2e-3)
    np.testing.assert_allclose(norm, ref_norm, rtol=1e-4 if offset == 0 else 2e-3)
    peak = np.unravel_index(np.argmax(corr[0]), corr[0].shape)
    assert (peak[0] - window // 2, peak[1] - window // 2) == (1, -2)  # b(p + d) = a(p) at d = the roll


def test_a_constant_window_has_no_energy():
    a = np.random.default_rng(1).random((32, 32)).astype(np.float32) * 50
    a[:16, :16] = 7.0
    corr, norm = correlate_windows(a, a, make_grid(a.shape, 16, 16))
    assert norm[0] < 1e-3 * norm[1:].min()
    assert np.abs(corr[0]).max() < 1e-3 * np.abs(corr[1:]).max()


def test_offset_windows_correlate_like_the_direct_computation_and_their_zero_lag_is_the_direct_zncc():
    # the no-deformation pass: b's windows moved by integer offsets (kept inside the frame). At zero lag
    # nothing wraps, so the plane's centre over the norm is the direct zero-normalised correlation there
    # (what `piv` takes instead of computing it again).
    rng = np.random.default_rng(4)
    a = (rng.random((48, 64)) * 100 + 30000).astype(np.float32)
    b = (np.roll(a, (2, -3), axis=(0, 1)) + rng.normal(0, 3, a.shape)).astype(np.float32)
    grid = make_grid(a.shape, 16, 16)
    dy = np.full((grid.ny, grid.nx), 2)
    dx = np.full((grid.ny, grid.nx), -3)
    dx[0, 0] = -9  # clipped at the frame's edge
    r, c, ay, ax = offset_corners(a.shape, grid, dy, dx)
    assert ax[0, 0] == 0 and ax[0, 1] == -3 and (ay[:-1] == 2).all() and (ay[-1] == 0).all()  # clipped
    corr, norm = correlate_windows(a, b, grid, corners_b=(r, c))
    w = grid.window
    y0 = (grid.oy + np.arange(grid.ny) * grid.step)[:, None] + 0 * dx
    x0 = (grid.ox + np.arange(grid.nx) * grid.step)[None, :] + 0 * dx
    direct = piv_window_zncc_reference(a, b, y0.ravel(), x0.ravel(), ay.ravel(), ax.ravel(), w)
    np.testing.assert_allclose(corr[:, w // 2, w // 2] / norm, direct, atol=2e-3)
    exact = ((ay == 2) & (ax == -3)).ravel()
    assert exact.sum() >= 6 and (direct[exact] > 0.95).all()  # the offset is the displacement: the match is at zero lag
    assert (direct[~exact] < 0.5).all()  # the clipped ones are not


def test_with_offset_windows_a_constant_window_has_exactly_no_energy():
    # at zero lag piv takes corr / norm as the direct ZNCC (NaN for a window without contrast): a saturated
    # window of a against a textured one of b must not get a coefficient from rounding noise
    grid = make_grid((64, 64), 16, 16)
    a = (np.random.default_rng(1).random((64, 64)) * 100 + 30000).astype(np.float32)
    a[:32, :32] = 30000.5
    b = (np.random.default_rng(2).random((64, 64)) * 100 + 30000).astype(np.float32)
    zero = np.zeros((grid.ny, grid.nx), np.int64)
    r, c, _, _ = offset_corners(a.shape, grid, zero, zero)
    corr, norm = correlate_windows(a, b, grid, corners_b=(r, c))
    constant = np.zeros((4, 4), bool)
    constant[:2, :2] = True
    assert (norm[constant.ravel()] == 0).all() and (norm[~constant.ravel()] > 0).all()
    assert np.abs(corr[constant.ravel()]).max() < 1e-3 * np.abs(corr[~constant.ravel()]).max()
