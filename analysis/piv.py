"""PIV: displacement between two frames on a window grid.

This first version is single-pass FFT cross-correlation, vectorised over all
windows, with a 3-point Gaussian sub-pixel fit. The full engine (multi-pass,
deformation, validation, predictor, optical-flow engines, presets) replaces it.
"""

from __future__ import annotations

import numpy as np
import scipy.fft

from .vectorfield import VectorField


def _windows(img: np.ndarray, window: int, step: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ny = (img.shape[0] - window) // step + 1
    nx = (img.shape[1] - window) // step + 1
    view = np.lib.stride_tricks.sliding_window_view(img, (window, window))[::step, ::step]
    view = view[:ny, :nx]
    y = np.arange(ny) * step + (window - 1) / 2.0
    x = np.arange(nx) * step + (window - 1) / 2.0
    return view, x, y


def _gauss3(cm: np.ndarray, c0: np.ndarray, cp: np.ndarray) -> np.ndarray:
    lm, l0, lp = (np.log(np.maximum(c, 1e-12)) for c in (cm, c0, cp))
    den = lm - 2 * l0 + lp
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.where(den < 0, (lm - lp) / (2 * den), 0.0)
    return np.clip(d, -0.5, 0.5)


def piv(
    frame_a: np.ndarray,
    frame_b: np.ndarray,
    *,
    preset: str = "balanced",
    window_px: int = 32,
    overlap: float = 0.5,
    mask: np.ndarray | None = None,
    predictor: VectorField | None = None,
) -> VectorField:
    """Single-pass FFT cross-correlation PIV (placeholder for the full engine).

    Parameters
    ----------
    frame_a, frame_b : numpy.ndarray
        2-D frames of equal shape, any numeric dtype.
    window_px : int
        Interrogation window side, px.
    overlap : float
        Window overlap fraction in [0, 1).

    Returns
    -------
    VectorField
    """
    a = np.nan_to_num(np.asarray(frame_a, dtype=np.float32))
    b = np.nan_to_num(np.asarray(frame_b, dtype=np.float32))
    step = max(1, round(window_px * (1 - overlap)))
    wa, x, y = _windows(a, window_px, step)
    wb, _, _ = _windows(b, window_px, step)
    wa = wa - wa.mean(axis=(-2, -1), keepdims=True)
    wb = wb - wb.mean(axis=(-2, -1), keepdims=True)
    fa = scipy.fft.rfft2(wa, workers=-1)
    fb = scipy.fft.rfft2(wb, workers=-1)
    corr = scipy.fft.irfft2(np.conj(fa) * fb, s=(window_px, window_px), workers=-1)
    corr = scipy.fft.fftshift(corr, axes=(-2, -1))
    ny, nx = corr.shape[:2]
    flat = corr.reshape(ny, nx, -1)
    k = flat.argmax(axis=-1)
    iy, ix = np.divmod(k, window_px)
    iy = np.clip(iy, 1, window_px - 2)
    ix = np.clip(ix, 1, window_px - 2)
    jj, ii = np.meshgrid(np.arange(nx), np.arange(ny))
    peak = corr[ii, jj, iy, ix]
    norm = np.sqrt((wa**2).sum(axis=(-2, -1)) * (wb**2).sum(axis=(-2, -1)))
    cmin = corr.min(axis=(-2, -1))
    shift = lambda c: c - cmin  # noqa: E731
    dy = _gauss3(shift(corr[ii, jj, iy - 1, ix]), shift(peak), shift(corr[ii, jj, iy + 1, ix]))
    dx = _gauss3(shift(corr[ii, jj, iy, ix - 1]), shift(peak), shift(corr[ii, jj, iy, ix + 1]))
    half = window_px // 2
    u = (ix - half + dx).astype(np.float32)
    v = (iy - half + dy).astype(np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = (peak / norm).astype(np.float32)
    valid = np.isfinite(q) & (norm > 0)
    u[~valid] = np.nan
    v[~valid] = np.nan
    return VectorField(
        x=x.astype(np.float32), y=y.astype(np.float32), u=u, v=v, valid=valid, quality=q,
        settings={"engine": "piv", "preset": preset, "passes": 1, "window_px": window_px, "step_px": step},
    )
