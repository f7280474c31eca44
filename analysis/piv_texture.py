"""Which PIV windows the images allow to correlate, judged from the images alone.

A window can only give a vector when both frames carry, inside it, a texture
with two-dimensional structure well above the camera noise: an unseeded
region (no particles), a dark or saturated background, or a straight edge or
stripe (structure along one direction only) cannot correlate, whatever the
motion. Such windows fail in every engine; they say nothing about whether
the motion was beyond the multipass (which is what the DIS seed is for).

The measure is the smallest eigenvalue of the window-averaged structure
tensor ``J = <grad I grad I^T>`` (central differences) of each frame, in units
of the gradient energy that white camera noise alone gives (``sigma_n^2 / 2``
per component); ``sigma_n`` is estimated from the frame itself by the robust
(median) form of Immerkaer's Laplacian-difference estimator (J. Immerkaer,
"Fast noise variance estimation", CVIU 64, 1996). On OpenPIV's real test
pairs the unseeded regions score 0.4-3, particle and gel textures 5-60.
"""

from __future__ import annotations

import cv2
import numpy as np

from .kernels import piv_laplace_diff, piv_structure_blocks
from .piv_correlation import Grid, window_means, window_sums_from_blocks

MIN_STRUCTURE = 3.0
"""Smallest eigenvalue of the structure tensor, in noise units, for a window to count as correlatable."""


def noise_sigma(img: np.ndarray, weight: np.ndarray | None = None, *, stride: int = 6) -> float:
    """Camera noise standard deviation of ``img`` (robust Immerkaer estimator), counts.

    Parameters
    ----------
    img : numpy.ndarray
        2-D float32 frame (finite).
    weight : numpy.ndarray, optional
        0/1 image of usable pixels; only pixels whose 3 x 3 neighbourhood is usable count.
    stride : int
        The estimator is evaluated at every ``stride``-th pixel along rows and columns (enough samples
        for a median; a 2048² frame still gives ~115 000).

    Returns
    -------
    float
        ``1.4826 * median(|img * L|) / 6`` (``L`` the Laplacian-difference mask, whose taps' squares
        sum to 36), at least ``1e-6`` of the frame's largest magnitude so that ratios to it stay finite.
    """
    img = np.asarray(img, np.float32)
    h, w = img.shape
    if h < 3 or w < 3:
        return 1e-6

    r = piv_laplace_diff(img, stride)
    if weight is not None:
        ok = cv2.erode(np.asarray(weight, np.float32), np.ones((3, 3), np.uint8))
        r = r[ok[1 : h - 1 : stride, 1 : w - 1 : stride] > 0]
    scale = max(float(img.max()), -float(img.min()))
    floor = 1e-6 * max(scale, 1.0)
    if r.size == 0:
        return floor
    return max(1.4826 * float(np.median(r)) / 6.0, floor)


def structure_in_noise_units(img: np.ndarray, grid: Grid, weight: np.ndarray | None = None) -> np.ndarray:
    """Smallest eigenvalue of each window's structure tensor over the white-noise level, ``(ny, nx)``.

    Parameters
    ----------
    img : numpy.ndarray
        2-D float32 frame (finite).
    grid : Grid
        The windows.
    weight : numpy.ndarray, optional
        0/1 image of usable pixels (used for the noise estimate only).

    Returns
    -------
    numpy.ndarray
        float64; about 1 for a window of pure noise, 0 for a constant one, >> 1 for a 2-D texture.
    """
    img = np.asarray(img, np.float32)
    h, w = img.shape
    hw, hs = grid.window // 2, grid.step // 2
    if grid.window % 2 == 0 and grid.step % 2 == 0 and hw % hs == 0 and grid.ny and grid.nx:
        # the same samples as below, summed in blocks of step/2 samples by one kernel (no gradient images)
        k = hw // hs
        blocks = piv_structure_blocks(img, grid.oy // 2, grid.ox // 2, grid.ny + k - 1, grid.nx + k - 1, hs)
        jxx, jyy, jxy = window_sums_from_blocks(blocks, k) / float(hw * hw)
        gx = gy = None
    elif grid.window % 2 == 0 and grid.step % 2 == 0:
        # central differences at every other pixel along rows and columns: a quarter of the work, 256
        # samples per 32 px window, plenty for a threshold
        p = np.pad(img, 1, mode="reflect")
        gx = 0.5 * (p[1 : h + 1 : 2, 2 : w + 2 : 2] - p[1 : h + 1 : 2, 0:w:2])
        gy = 0.5 * (p[2 : h + 2 : 2, 1 : w + 1 : 2] - p[0:h:2, 1 : w + 1 : 2])
        grid = Grid(grid.window // 2, grid.step // 2, grid.oy // 2, grid.ox // 2, grid.ny, grid.nx)
    else:
        gx = np.zeros_like(img)
        gy = np.zeros_like(img)
        np.subtract(img[:, 2:], img[:, :-2], out=gx[:, 1:-1])
        np.subtract(img[2:, :], img[:-2, :], out=gy[1:-1, :])
        gx *= 0.5
        gy *= 0.5
    if gx is not None:
        jxx = window_means(gx * gx, grid)
        jyy = window_means(gy * gy, grid)
        jxy = window_means(gx * gy, grid)
    half_tr = 0.5 * (jxx + jyy)
    lam_min = half_tr - np.sqrt(np.maximum(half_tr**2 - (jxx * jyy - jxy**2), 0.0))
    sigma = noise_sigma(img, weight)
    return lam_min / (0.5 * sigma * sigma)


def correlatable_windows(
    a: np.ndarray, b: np.ndarray, grid: Grid, weight: np.ndarray | None = None, *, min_structure: float = MIN_STRUCTURE
) -> np.ndarray:
    """Windows where both frames have a 2-D texture above their noise (they can correlate), ``(ny, nx)`` bool.

    Parameters
    ----------
    a, b : numpy.ndarray
        2-D float32 frames (finite) of equal shape.
    grid : Grid
        The windows.
    weight : numpy.ndarray, optional
        0/1 image of usable pixels.
    min_structure : float
        Threshold on `structure_in_noise_units` (both frames must pass).

    Returns
    -------
    numpy.ndarray
        Bool.
    """
    if grid.ny == 0 or grid.nx == 0:
        return np.zeros((grid.ny, grid.nx), bool)
    qa = structure_in_noise_units(a, grid, weight)
    qb = structure_in_noise_units(b, grid, weight)
    return (qa >= min_structure) & (qb >= min_structure)


def failed_regions(valid: np.ndarray, considered: np.ndarray, *, min_valid_share: float = 0.6) -> np.ndarray:
    """Invalid vectors of ``considered`` windows that are not isolated (most of their neighbours failed too).

    An invalid window surrounded by valid ones already has a good estimate of its motion (their
    mean, used to replace it); a seed cannot improve it. Only failed *regions* say that the motion
    may be beyond the multipass.

    Parameters
    ----------
    valid : numpy.ndarray
        Bool ``(ny, nx)``.
    considered : numpy.ndarray
        Bool ``(ny, nx)``: windows that count (inside the mask and correlatable).
    min_valid_share : float
        An invalid window is isolated when at least this share of its 8-neighbours (those inside the
        grid) is valid.

    Returns
    -------
    numpy.ndarray
        Bool ``(ny, nx)``.
    """
    ny, nx = valid.shape

    def neighbours(m: np.ndarray) -> np.ndarray:
        p = np.pad(m.astype(np.int32), 1)
        return sum(p[1 + di : 1 + di + ny, 1 + dj : 1 + dj + nx] for di in (-1, 0, 1) for dj in (-1, 0, 1)) - m

    valid = np.asarray(valid, bool)
    n_valid = neighbours(valid)
    n_all = neighbours(np.ones(valid.shape, bool))
    return considered & ~valid & (n_valid < min_valid_share * np.maximum(n_all, 1))
