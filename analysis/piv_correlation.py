"""Windowed FFT cross-correlation, vectorised over all interrogation windows.

One batched real FFT (``scipy.fft.rfft2`` with ``workers``) transforms every
window at once. Measured here (2048² frame, 2 cores, W32 step 16, forward and
inverse): scipy.fft 0.13 s for all 16 129 windows; a Python loop of
``cv2.dft`` needs ~0.1 s for the forward transforms of 4 096 windows alone, so
scipy's batched transform is the one used (``tools/bench_piv.py --fft``
repeats that measurement).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft

from .kernels import piv_block_moments, piv_centred_windows, piv_cross_spectrum


@dataclass(frozen=True)
class Grid:
    """A regular grid of square windows on a frame.

    Attributes
    ----------
    window : int
        Window side, px.
    step : int
        Distance between window corners, px.
    oy, ox : int
        Top-left corner of the first window, px.
    ny, nx : int
        Number of windows along rows and columns (0 if the frame is smaller than a window).
    """

    window: int
    step: int
    oy: int
    ox: int
    ny: int
    nx: int

    @property
    def x(self) -> np.ndarray:
        """Window centres along columns, px (pixel ``j`` is centred on ``j``)."""
        return (self.ox + np.arange(self.nx) * self.step + (self.window - 1) / 2.0).astype(np.float32)

    @property
    def y(self) -> np.ndarray:
        """Window centres along rows, px."""
        return (self.oy + np.arange(self.ny) * self.step + (self.window - 1) / 2.0).astype(np.float32)


def make_grid(shape: tuple[int, int], window: int, step: int) -> Grid:
    """The grid of windows of side ``window`` every ``step`` px, centred on the frame.

    Parameters
    ----------
    shape : tuple of int
        Frame ``(rows, cols)``.
    window, step : int
        Window side and spacing, px.

    Returns
    -------
    Grid
        ``ny`` or ``nx`` is 0 when the frame is smaller than one window.
    """
    h, w = shape
    ny = max(0, (h - window) // step + 1)
    nx = max(0, (w - window) // step + 1)
    oy = (h - window - (ny - 1) * step) // 2 if ny else 0
    ox = (w - window - (nx - 1) * step) // 2 if nx else 0
    return Grid(window, step, oy, ox, ny, nx)


def offset_corners(shape: tuple[int, int], grid: Grid, dy: np.ndarray, dx: np.ndarray) -> tuple[np.ndarray, ...]:
    """Top-left corners of the windows of ``grid`` shifted by integer offsets ``(dy, dx)`` (each ``(ny, nx)``).

    The shifted windows are kept inside a frame of ``shape``.

    Returns
    -------
    r, c : numpy.ndarray
        int64 ``(ny, nx)`` corners.
    dy, dx : numpy.ndarray
        The offsets actually applied (clipped so that every window stays inside).
    """
    w = grid.window
    h, wd = shape
    r0 = (grid.oy + np.arange(grid.ny) * grid.step)[:, None]
    c0 = (grid.ox + np.arange(grid.nx) * grid.step)[None, :]
    r = np.clip(r0 + dy, 0, h - w)
    c = np.clip(c0 + dx, 0, wd - w)
    return r, c, r - r0, c - c0


def extract_windows(img: np.ndarray, grid: Grid) -> np.ndarray:
    """A strided view ``(ny, nx, window, window)`` of the windows of ``img`` (no copy)."""
    w = grid.window
    sub = img[grid.oy : grid.oy + (grid.ny - 1) * grid.step + w, grid.ox : grid.ox + (grid.nx - 1) * grid.step + w]
    return np.lib.stride_tricks.sliding_window_view(sub, (w, w))[:: grid.step, :: grid.step]


def window_means(img: np.ndarray, grid: Grid) -> np.ndarray:
    """Mean of ``img`` over every window of ``grid``, ``(ny, nx)`` float64 (one pass over the frame, not per window).

    When the step divides the window, from sums of step x step blocks (one pass over the frame);
    otherwise from a summed-area table.
    """
    w, st = grid.window, grid.step
    if w % st == 0:
        k = w // st
        nby, nbx = grid.ny + k - 1, grid.nx + k - 1
        sub = img[grid.oy : grid.oy + nby * st, grid.ox : grid.ox + nbx * st]
        tot = window_sums_from_blocks(sub.reshape(nby, st, nbx, st).sum(axis=3).sum(axis=1, dtype=np.float64), k)
    else:
        s = cv2.integral(np.asarray(img, np.float32), sdepth=cv2.CV_64F)
        r0 = grid.oy + np.arange(grid.ny) * st
        c0 = grid.ox + np.arange(grid.nx) * st
        r1, c1 = r0 + w, c0 + w
        tot = s[r1][:, c1] - s[r0][:, c1] - s[r1][:, c0] + s[r0][:, c0]
    return tot / float(w * w)


def window_sums_from_blocks(blocks: np.ndarray, k: int) -> np.ndarray:
    """Sums over every ``k`` x ``k`` group of adjacent blocks, ``(..., nby - k + 1, nbx - k + 1)`` float64."""
    c = np.zeros((*blocks.shape[:-2], blocks.shape[-2] + 1, blocks.shape[-1] + 1), np.float64)
    np.cumsum(blocks, axis=-2, out=c[..., 1:, 1:])
    np.cumsum(c[..., 1:, 1:], axis=-1, out=c[..., 1:, 1:])
    return c[..., k:, k:] - c[..., :-k, k:] - c[..., k:, :-k] + c[..., :-k, :-k]


def _centred(win: np.ndarray, weight: np.ndarray | None, mean: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    if weight is None:
        if mean is None:
            mean = win.mean(axis=(-2, -1), keepdims=True, dtype=np.float32)
        c = win - mean
    else:
        n = weight.sum(axis=(-2, -1), keepdims=True, dtype=np.float32)
        mean = (win * weight).sum(axis=(-2, -1), keepdims=True, dtype=np.float32) / np.maximum(n, 1)
        c = (win - mean) * weight
    energy = np.einsum("...ij,...ij->...", c, c, dtype=np.float32)
    return c, energy


def correlate_windows(
    img_a: np.ndarray,
    img_b: np.ndarray,
    grid: Grid,
    *,
    weight: np.ndarray | None = None,
    workers: int = 2,
    cache: dict | None = None,
    corners_b: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Circular cross-correlation of every window of ``img_a`` with the same window of ``img_b``.

    Each window has its mean removed (over the pixels where ``weight`` is
    non-zero, which are the only ones that contribute).

    Parameters
    ----------
    img_a, img_b : numpy.ndarray
        float32 frames (finite) of equal shape.
    grid : Grid
        The windows.
    weight : numpy.ndarray, optional
        float32 0/1 image: pixels that count (mask and finite pixels).
    workers : int
        Threads of ``scipy.fft``.
    cache : dict, optional
        Keeps the transform of ``img_a``'s windows between calls with the same grid
        (frame ``a`` is never warped, so repeated passes on one grid reuse it).
    corners_b : tuple of numpy.ndarray, optional
        ``(r, c)``, int64 ``(ny, nx)`` top-left corners of ``b``'s windows to use instead of the grid's
        (windows shifted by an integer offset, `offset_corners`).

    Returns
    -------
    corr : numpy.ndarray
        float32 ``(ny*nx, window, window)``; zero lag at index ``window // 2``;
        entry ``[k, window//2 + dy, window//2 + dx]`` is ``sum a(p) b(p + (dy, dx))``.
    norm : numpy.ndarray
        float32 ``(ny*nx,)``: ``sqrt(sum a² sum b²)`` of the centred windows,
        so ``corr / norm`` is a correlation coefficient.
    """
    w = grid.window
    n = grid.ny * grid.nx
    wt = None if weight is None else extract_windows(weight, grid)
    exact = corners_b is not None and wt is None
    cached = cache is not None and cache.get("grid") == grid and cache.get("weight") is weight
    if cached and cache.get("exact") == exact:
        fa, ea = cache["fa"], cache["ea"]
    elif exact:
        # with offset windows both sides are centred in space (two-pass energies, exactly 0 for a constant
        # window): at zero lag ``corr / norm`` is then the direct zero-normalised correlation
        r0 = (grid.oy + np.arange(grid.ny) * grid.step)[:, None] + np.zeros((1, grid.nx), np.int64)
        c0 = (grid.ox + np.arange(grid.nx) * grid.step)[None, :] + np.zeros((grid.ny, 1), np.int64)
        ca, ea = piv_centred_windows(img_a, r0, c0, w)
        fa = scipy.fft.rfft2(ca, workers=workers)
        del ca
        if cache is not None:
            cache.update(grid=grid, weight=weight, fa=fa, ea=ea, exact=exact)
    else:
        fa, ea = _window_transforms(img_a, grid, wt, workers)
        if cache is not None:
            cache.update(grid=grid, weight=weight, fa=fa, ea=ea, exact=exact)  # never changed in place below
    if corners_b is None:
        fb, eb = _window_transforms(img_b, grid, wt, workers)
    else:
        if wt is None:
            cb, eb = piv_centred_windows(img_b, *corners_b, w)
        else:
            cb, eb = _centred(np.lib.stride_tricks.sliding_window_view(img_b, (w, w))[corners_b], wt)
        fb = scipy.fft.rfft2(cb, workers=workers)
        del cb
    # conj(fa) fb; for an even window times (-1)^(i+j), which puts zero lag at index w//2 (half a period)
    piv_cross_spectrum(fb.reshape(n, w, -1), fa.reshape(n, w, -1), w % 2 == 0)
    del fa
    corr = _inverse_rfft2(fb, w, workers)
    if w % 2:
        corr = np.roll(corr, (w // 2, w // 2), axis=(-2, -1))
    return corr.reshape(n, w, w).astype(np.float32, copy=False), np.sqrt(ea * eb).reshape(n)


def _inverse_rfft2(spectra: np.ndarray, w: int, workers: int) -> np.ndarray:
    """``scipy.fft.irfft2(spectra, s=(w, w))`` over the last two axes, as its two 1-D passes (``spectra`` is reused).

    The same transforms in the same order, so the same floats; pocketfft's 2-D inverse of a batch of small
    windows took 1.3-1.9x as long (measured on 961 windows of 64² and 3969 of 32², float32).
    """
    rows = scipy.fft.ifft(spectra, axis=-2, workers=workers, overwrite_x=True)
    return scipy.fft.irfft(rows, n=w, axis=-1, workers=workers, overwrite_x=True)


def _window_transforms(img: np.ndarray, grid: Grid, wt: np.ndarray | None, workers: int) -> tuple[np.ndarray, ...]:
    """``rfft2`` of every mean-free window of ``img`` and the windows' energies ``sum (x - mean)²`` ``(ny, nx)``.

    Without a weight, and when the step divides the window, the windows are transformed as they are
    (after removing the frame's mean, so that float32 keeps its precision) and the window mean is removed
    in the frequency domain, where it is the zero-frequency bin alone; the energies come from block sums.
    That saves a centred copy of every window (each pixel sits in four windows at 50 % overlap).
    """
    if wt is not None or grid.window % grid.step or grid.ny == 0 or grid.nx == 0:
        c, e = _centred(extract_windows(img, grid), wt)
        return scipy.fft.rfft2(c, workers=workers), e
    off = np.mean(img[:: max(1, img.shape[0] // 64), :: max(1, img.shape[1] // 64)], dtype=np.float64)
    k = grid.window // grid.step
    sums, x = piv_block_moments(img, off, grid.oy, grid.ox, grid.ny + k - 1, grid.nx + k - 1, grid.step)
    f = scipy.fft.rfft2(extract_windows(x, Grid(grid.window, grid.step, 0, 0, grid.ny, grid.nx)), workers=workers)
    f[..., 0, 0] = 0
    s1, s2 = window_sums_from_blocks(sums, k)
    return f, np.maximum(s2 - s1 * s1 / float(grid.window**2), 0.0).astype(np.float32)
