"""Dense optical flow (OpenCV DIS and Farneback) sampled on the PIV window grid.

Both flows follow our convention: ``a(x) ~ b(x + flow(x))``. The dense flow is
averaged over each window of the grid (the same grid PIV uses for the same
window and overlap), and checked like a PIV vector: the correlation
coefficient of the window of ``a`` with ``b`` warped by the window-averaged
flow (interpolated between window centres, as PIV deforms) must reach
``min_correlation``, and the normalised median test must pass. ``quality``
is that correlation coefficient (in [-1, 1]).

OpenCV 5.1 API: ``cv2.DISOpticalFlow_create(preset)`` (presets
``cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST/FAST/MEDIUM``) and
``cv2.calcOpticalFlowFarneback``; both take 8-bit frames, so the pair is
scaled to 8 bits with one common range (0.1-99.9 percentiles).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from gelstream.errors import bad_value

from .piv_correlation import extract_windows, make_grid
from .piv_deform import warp_frame
from .piv_validation import normalized_median_outliers, replace_invalid
from .vectorfield import VectorField

DIS_PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}


def to_uint8_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale two finite float frames to uint8 with the same range (0.1 and 99.9 percentiles of ``a``)."""
    sub = a[::4, ::4]
    lo, hi = np.percentile(sub, [0.1, 99.9]) if sub.size else (0.0, 1.0)
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    return tuple(cv2.convertScaleAbs(np.clip((f - lo) * scale, 0, 255)) for f in (a, b))


def dense_flow(a: np.ndarray, b: np.ndarray, *, engine: str = "dis", dis_preset: str = "medium") -> np.ndarray:
    """Dense flow ``(rows, cols, 2)`` float32 (``[..., 0]`` = u along columns) from ``a`` to ``b``.

    Parameters
    ----------
    a, b : numpy.ndarray
        Finite float frames of equal shape.
    engine : str
        ``"dis"`` or ``"farneback"``.
    dis_preset : str
        DIS preset, one of ``DIS_PRESETS``.

    Returns
    -------
    numpy.ndarray
    """
    a8, b8 = to_uint8_pair(a, b)
    if engine == "dis":
        if dis_preset not in DIS_PRESETS:
            raise bad_value("dis_preset", dis_preset, f"use one of {tuple(DIS_PRESETS)}")
        dis = cv2.DISOpticalFlow_create(DIS_PRESETS[dis_preset])
        return dis.calc(a8, b8, None)
    if engine == "farneback":
        return cv2.calcOpticalFlowFarneback(a8, b8, None, 0.5, 5, 21, 5, 7, 1.5, 0)
    raise bad_value("engine", engine, "use 'dis' or 'farneback' for optical flow")


def _window_zncc(a: np.ndarray, bw: np.ndarray, grid) -> np.ndarray:
    wa = extract_windows(a, grid)
    wb = extract_windows(bw, grid)
    ca = wa - wa.mean(axis=(-2, -1), keepdims=True)
    cb = wb - wb.mean(axis=(-2, -1), keepdims=True)
    num = np.einsum("...ij,...ij->...", ca, cb)
    den = np.sqrt(np.einsum("...ij,...ij->...", ca, ca) * np.einsum("...ij,...ij->...", cb, cb))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / den, np.nan)


def optical_flow(
    a: np.ndarray,
    b: np.ndarray,
    *,
    engine: str = "dis",
    window_px: int = 32,
    overlap: float = 0.5,
    weight: np.ndarray | None = None,
    min_coverage: float = 0.5,
    min_correlation: float = 0.4,
    median_threshold: float = 2.0,
    dis_preset: str = "medium",
    settings: dict[str, Any] | None = None,
) -> VectorField:
    """Optical-flow engine: dense flow averaged on the PIV window grid.

    Parameters
    ----------
    a, b : numpy.ndarray
        Finite float32 frames of equal shape.
    engine : str
        ``"dis"`` or ``"farneback"``.
    window_px, overlap : int, float
        Grid of windows, as for PIV.
    weight : numpy.ndarray, optional
        float32 0/1 image of usable pixels (mask and finite pixels).
    min_coverage, min_correlation, median_threshold : float
        Validation, as for PIV.
    dis_preset : str
        DIS preset.
    settings : dict, optional
        Settings to record in the field.

    Returns
    -------
    VectorField
        ``quality`` is the window correlation coefficient after warping by the flow.
    """
    settings = dict(settings or {})
    step = max(1, round(window_px * (1 - overlap)))
    grid = make_grid(a.shape, window_px, step)
    settings.update(engine=engine, window_px=window_px, step_px=step)
    if engine == "dis":
        settings["dis_preset"] = dis_preset
    if grid.ny == 0 or grid.nx == 0:
        z = np.zeros((0, 0), np.float32)
        return VectorField(np.zeros(0, np.float32), np.zeros(0, np.float32), z, z.copy(), np.zeros((0, 0), bool),
                           z.copy(), {**settings, "empty_reason": f"frame {a.shape} is smaller than {window_px} px"})
    flow = dense_flow(a, b, engine=engine, dis_preset=dis_preset)
    u = extract_windows(flow[..., 0], grid).mean(axis=(-2, -1), dtype=np.float32)
    v = extract_windows(flow[..., 1], grid).mean(axis=(-2, -1), dtype=np.float32)
    finite = np.isfinite(u) & np.isfinite(v)
    # check the grid field itself (not the dense flow, which can match locally while its window mean is wrong)
    bw = warp_frame(b, grid.x, grid.y, np.where(finite, u, 0), np.where(finite, v, 0), interp="bspline")
    rho = _window_zncc(a, bw, grid).astype(np.float32)
    cov = np.ones(u.shape, np.float32) if weight is None else extract_windows(weight, grid).mean(axis=(-2, -1))
    inside = cov >= max(min_coverage, 1e-6)
    valid = inside & np.isfinite(u) & np.isfinite(v) & (np.nan_to_num(rho, nan=-1) >= min_correlation)
    if median_threshold > 0:
        valid &= ~normalized_median_outliers(u, v, valid, threshold=median_threshold)
    ru, rv = replace_invalid(u, v, valid, inside)
    ru = np.where(inside, ru, np.nan).astype(np.float32)
    rv = np.where(inside, rv, np.nan).astype(np.float32)
    return VectorField(grid.x, grid.y, ru, rv, valid, np.where(inside, rho, np.nan).astype(np.float32), settings)
