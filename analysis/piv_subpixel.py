"""Correlation peak location to sub-pixel precision, vectorised over windows.

Methods (``subpixel=``):

- ``"gauss3"``: the separable 3-point Gaussian fit along rows and columns
  (falls back to the parabola where a neighbour is not positive);
- ``"parabolic"``: the separable 3-point parabola;
- ``"gauss2d"``: least-squares 2-D Gaussian on the 3 x 3 neighbourhood
  (Nobach & Honkanen 2005: a quadric fitted to ``ln c``; it accounts for
  elongated, tilted peaks);
- ``"parabolic2d"``: the same quadric fitted to ``c``.

Peak locking (the bias of a fit towards integer displacement) is measured
by ``tools/bench_piv.py --peak-locking`` and documented in ``docs/piv.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value

from .kernels import piv_peaks

SUBPIXEL_METHODS = ("gauss3", "parabolic", "gauss2d", "parabolic2d")

# least-squares quadric on the 3x3 stencil: f = c0 + c1 x + c2 y + c3 x^2 + c4 x y + c5 y^2
_YY, _XX = np.mgrid[-1:2, -1:2]
_DESIGN = np.stack([np.ones(9), _XX.ravel(), _YY.ravel(), _XX.ravel() ** 2, (_XX * _YY).ravel(), _YY.ravel() ** 2], 1)
_PINV = np.linalg.pinv(_DESIGN).astype(np.float64)


@dataclass(frozen=True)
class Peaks:
    """Peak of each correlation plane.

    Attributes
    ----------
    dy, dx : numpy.ndarray
        Displacement at the peak, px (float32), NaN where no peak could be fitted.
    height : numpy.ndarray
        Correlation value at the integer peak.
    second : numpy.ndarray
        Highest value outside the ``(2*exclude+1)²`` neighbourhood of the peak.
    at_edge : numpy.ndarray
        True where the integer peak is within 1 px of the ±window/2 lag limit
        (the displacement is at or beyond the correlation's range).
    """

    dy: np.ndarray
    dx: np.ndarray
    height: np.ndarray
    second: np.ndarray
    at_edge: np.ndarray


def _three_point(cm: np.ndarray, c0: np.ndarray, cp: np.ndarray, gaussian: bool) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        den_p = cm - 2 * c0 + cp
        d_par = np.where(den_p < 0, 0.5 * (cm - cp) / den_p, 0.0)
        if not gaussian:
            return d_par
        pos = (cm > 0) & (c0 > 0) & (cp > 0)
        lm, l0, lp = (np.log(np.where(pos, c, 1.0)) for c in (cm, c0, cp))
        den_g = lm - 2 * l0 + lp
        d_g = np.where(den_g < 0, 0.5 * (lm - lp) / den_g, 0.0)
    return np.where(pos, d_g, d_par)


def _quadric(stencil: np.ndarray, gaussian: bool) -> tuple[np.ndarray, np.ndarray]:
    s = stencil.reshape(-1, 9).astype(np.float64)
    if gaussian:
        pos = (s > 0).all(axis=1)
        f = np.log(np.where(s > 0, s, 1.0))
    else:
        pos = np.ones(len(s), bool)
        f = s
    c = f @ _PINV.T
    c1, c2, c3, c4, c5 = c[:, 1], c[:, 2], c[:, 3], c[:, 4], c[:, 5]
    det = 4 * c3 * c5 - c4 * c4
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = pos & (det > 0) & (c3 < 0)
        dx = np.where(ok, (c4 * c2 - 2 * c5 * c1) / det, np.nan)
        dy = np.where(ok, (c4 * c1 - 2 * c3 * c2) / det, np.nan)
    bad = ~ok | (np.abs(dx) > 1) | (np.abs(dy) > 1)
    if bad.any():  # fall back to the separable fit where the quadric is not a maximum
        fy = _three_point(s[:, 1], s[:, 4], s[:, 7], gaussian)
        fx = _three_point(s[:, 3], s[:, 4], s[:, 5], gaussian)
        dx = np.where(bad, fx, dx)
        dy = np.where(bad, fy, dy)
    return dy, dx


def find_peaks(corr: np.ndarray, *, subpixel: str = "gauss3", exclude_px: int = 2, unbias: bool = True) -> Peaks:
    """Locate the highest peak of each plane, fit it to sub-pixel precision, and find the second peak.

    Parameters
    ----------
    corr : numpy.ndarray
        ``(n, w, w)`` correlation planes, zero lag at index ``w // 2`` (not changed).
    subpixel : str
        One of ``SUBPIXEL_METHODS``.
    exclude_px : int
        Half-width of the neighbourhood excluded around the first peak when looking for the second.
    unbias : bool
        Divide the 3 x 3 stencil by the window overlap ``(1 - |dy|/w)(1 - |dx|/w)`` before the fit
        (removes the bias towards zero of displacements that are not compensated by a window shift).

    Returns
    -------
    Peaks
    """
    if subpixel not in SUBPIXEL_METHODS:
        raise bad_value("subpixel", subpixel, f"use one of {SUBPIXEL_METHODS}")
    w = corr.shape[-1]
    iy, ix, stencil, second = piv_peaks(corr, exclude_px)
    offs = np.arange(-1, 2)
    height = stencil[:, 1, 1].copy()
    if unbias:
        # the circular correlation of non-periodic windows carries signal only where they overlap:
        # (w - |dy|)(w - |dx|) / w², a slope that pulls the fit towards zero lag; divide it out
        half = w // 2
        ly = np.abs(iy[:, None] - half + offs) / w
        lx = np.abs(ix[:, None] - half + offs) / w
        stencil = stencil / np.maximum((1 - ly)[:, :, None] * (1 - lx)[:, None, :], 1.0 / w)
    finite = np.isfinite(stencil).all(axis=(1, 2))
    stencil = np.where(finite[:, None, None], stencil, 0.0)
    if subpixel in ("gauss3", "parabolic"):
        g = subpixel == "gauss3"
        fy = _three_point(stencil[:, 0, 1], stencil[:, 1, 1], stencil[:, 2, 1], g)
        fx = _three_point(stencil[:, 1, 0], stencil[:, 1, 1], stencil[:, 1, 2], g)
    else:
        fy, fx = _quadric(stencil, subpixel == "gauss2d")
    fy = np.clip(fy, -1.0, 1.0)
    fx = np.clip(fx, -1.0, 1.0)
    half = w // 2
    dy = (iy - half + fy).astype(np.float32)
    dx = (ix - half + fx).astype(np.float32)
    dy[~finite] = np.nan
    dx[~finite] = np.nan
    at_edge = (iy <= 1) | (iy >= w - 2) | (ix <= 1) | (ix >= w - 2)
    return Peaks(dy, dx, height, second, at_edge)
