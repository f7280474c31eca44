"""Window deformation: warp a frame by a displacement field given on a window grid.

Frame ``b`` is sampled at ``x + u(x)`` so that, when ``u`` is right, the warped
``b`` equals frame ``a``; a pass then measures the residual. The field is
bilinear between grid nodes and extrapolated linearly beyond the outer
nodes (a contraction stays linear up to the frame edge).

Interpolation (``interp=``): ``"bspline"`` (default) is the cubic B-spline
(coefficients by a 15-tap separable FIR that inverts the B-spline sampling
to ~1e-4, `bspline_coefficients`; taps in `kernels.piv_warp_cubic`);
``"cubic"`` is Catmull-Rom cubic convolution (same kernel, no prefilter);
``"cv2_cubic"`` and ``"cv2_linear"`` use ``cv2.remap`` on dense maps.
Measured on particle images (sigma 1 px, W32, uniform shift 0.3 px, the
bias of the final vector after one deformation): B-spline +0.002 px,
Catmull-Rom +0.016 px, OpenCV cubic -0.018 px (its a = -0.75 does not even
reproduce a linear ramp: a 0.3 px shift of a ramp comes out as 0.342 px).
The interpolation error returns as a bias of the final vectors that looks
like peak locking, so the B-spline is the default.
"""

from __future__ import annotations

import cv2
import numpy as np
import scipy.sparse

from gelstream.errors import bad_value

from .kernels import piv_warp_cubic
from .piv_presets import INTERPOLATIONS


def _bspline_fir(half: int = 7) -> np.ndarray:
    z = np.sqrt(3.0) - 2.0
    k = np.arange(-half, half + 1)
    h = z ** np.abs(k)
    return (h / h.sum()).astype(np.float32)  # the exact inverse of [1, 4, 1]/6 is proportional to z^|k|


_FIR = _bspline_fir()


def bspline_coefficients(img: np.ndarray) -> np.ndarray:
    """Cubic B-spline coefficients of ``img`` (mirror boundary), float32.

    Parameters
    ----------
    img : numpy.ndarray
        2-D float32 image.

    Returns
    -------
    numpy.ndarray
        Coefficients whose B-spline interpolates ``img`` at the pixels (to ~1e-4 relative).
    """
    return cv2.sepFilter2D(np.asarray(img, np.float32), cv2.CV_32F, _FIR, _FIR, borderType=cv2.BORDER_REFLECT_101)


def _pad_axis(x: np.ndarray, g: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Add one node on each side along ``axis`` by linear extrapolation (2 nodes minimum)."""
    if len(x) == 1:
        x = np.array([x[0] - 1.0, x[0] + 1.0])
        g = np.concatenate([g, g], axis=axis)
    step = float(x[1] - x[0])
    first = np.take(g, [0], axis) * 2 - np.take(g, [1], axis)
    last = np.take(g, [-1], axis) * 2 - np.take(g, [-2], axis)
    return np.concatenate([[x[0] - step], x, [x[-1] + step]]), np.concatenate([first, g, last], axis=axis)


def _pad_both(g: np.ndarray) -> np.ndarray:
    """`_pad_axis` along columns, then rows, of a grid of at least 2 x 2 nodes (the same floats, one array)."""
    ny, nx = g.shape
    out = np.empty((ny + 2, nx + 2))
    out[1:-1, 1:-1] = g
    out[1:-1, 0] = g[:, 0] * 2 - g[:, 1]
    out[1:-1, -1] = g[:, -1] * 2 - g[:, -2]
    out[0] = out[1] * 2 - out[2]
    out[-1] = out[-2] * 2 - out[-3]
    return out


def padded_grid(x: np.ndarray, y: np.ndarray, u: np.ndarray, v: np.ndarray):
    """The grid with one extrapolated node on each side: ``(x0, y0, step_x, step_y, gu, gv)``."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if len(x) >= 2 and len(y) >= 2:
        sx, sy = float(x[1] - x[0]), float(y[1] - y[0])
        x0, y0 = x[0] - sx, y[0] - sy
        return (float(x0), float(y0), float(x[0] - x0), float(y[0] - y0),
                _pad_both(np.asarray(u, float)), _pad_both(np.asarray(v, float)))
    xs, gu = _pad_axis(np.asarray(x, float), np.asarray(u, float), 1)
    ys, gu = _pad_axis(np.asarray(y, float), gu, 0)
    _, gv = _pad_axis(np.asarray(x, float), np.asarray(v, float), 1)
    _, gv = _pad_axis(np.asarray(y, float), gv, 0)
    return float(xs[0]), float(ys[0]), float(xs[1] - xs[0]), float(ys[1] - ys[0]), gu, gv


def _hat_matrix(nodes0: float, step: float, n_nodes: int, centres: np.ndarray, window: int | None) -> np.ndarray:
    """Weights ``(len(centres), n_nodes)`` of bilinear interpolation, averaged over a window if given."""
    c = np.asarray(centres, float)
    pos = c[:, None] if window is None else c[:, None] + (np.arange(window) - (window - 1) / 2.0)[None, :]
    f = (pos - nodes0) / step
    i = np.clip(np.floor(f).astype(int), 0, n_nodes - 2)
    t = f - i
    at = (np.arange(len(c))[:, None] * n_nodes + i).ravel()
    # one bincount adds in the order of np.add.at(m, i, 1 - t) then np.add.at(m, i + 1, t): the same sums
    m = np.bincount(np.concatenate([at, at + 1]), weights=np.concatenate([(1 - t).ravel(), t.ravel()]),
                    minlength=len(c) * n_nodes).reshape(len(c), n_nodes)
    return m / pos.shape[1]


def resample_field(
    x: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    x_new: np.ndarray,
    y_new: np.ndarray,
    *,
    window: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear resampling of a grid field (linear extrapolation outside), the same rule the warp uses.

    Parameters
    ----------
    x, y : numpy.ndarray
        Source grid centres (uniform spacing), px.
    u, v : numpy.ndarray
        Finite source field ``(len(y), len(x))``.
    x_new, y_new : numpy.ndarray
        Target centres, px.
    window : int, optional
        If given, the mean of the interpolated field over the ``window`` x ``window``
        pixels centred on each target (what a deformed window actually received).

    Returns
    -------
    tuple of numpy.ndarray
        float64 ``(u, v)`` of shape ``(len(y_new), len(x_new))``.
    """
    x0, y0, sx, sy, gu, gv = padded_grid(x, y, u, v)
    my = scipy.sparse.csr_array(_hat_matrix(y0, sy, gu.shape[0], y_new, window))
    mx = scipy.sparse.csr_array(_hat_matrix(x0, sx, gu.shape[1], x_new, window))
    # sparse products (a few nodes per row): dense `my @ gu @ mx.T` went to OpenBLAS's threads above ~1024²,
    # which then spin for a while and take the cores from scipy.fft's and numba's threads
    return (mx @ (my @ gu).T).T, (mx @ (my @ gv).T).T


def warp_frame(
    img: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    *,
    interp: str = "bspline",
    coefficients: np.ndarray | None = None,
) -> np.ndarray:
    """Sample ``img`` at ``(col + u, row + v)`` with ``u, v`` interpolated from the grid.

    Parameters
    ----------
    img : numpy.ndarray
        2-D float32 frame (finite).
    x, y : numpy.ndarray
        Grid centres, px.
    u, v : numpy.ndarray
        Finite grid field, px.
    interp : str
        One of ``INTERPOLATIONS``.
    coefficients : numpy.ndarray, optional
        `bspline_coefficients` of ``img``, when already computed (``"bspline"`` only).

    Returns
    -------
    numpy.ndarray
        float32 frame of the same shape; samples outside the frame get the frame's mean
        (``cv2_*``: the edge is replicated).
    """
    if interp not in INTERPOLATIONS:
        raise bad_value("interp", interp, f"use one of {INTERPOLATIONS}")
    x0, y0, sx, sy, gu, gv = padded_grid(x, y, u, v)
    fill = float(np.mean(img[:: max(1, img.shape[0] // 64), :: max(1, img.shape[1] // 64)]))
    if interp == "bspline":
        coef = bspline_coefficients(img) if coefficients is None else coefficients
        return piv_warp_cubic(coef, gu, gv, x0=x0, y0=y0, step_x=sx, step_y=sy, bspline=True, fill=fill)
    if interp == "cubic":
        return piv_warp_cubic(img, gu, gv, x0=x0, y0=y0, step_x=sx, step_y=sy, fill=fill)
    h, w = img.shape
    du, dv = resample_field(x, y, u, v, np.arange(w), np.arange(h))
    mx = (du + np.arange(w)[None, :]).astype(np.float32)
    my = (dv + np.arange(h)[:, None]).astype(np.float32)
    flag = cv2.INTER_CUBIC if interp == "cv2_cubic" else cv2.INTER_LINEAR
    return cv2.remap(img, mx, my, flag, borderMode=cv2.BORDER_REPLICATE)
