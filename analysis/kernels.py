"""The numba kernels of `gelstream.analysis` (the only module here that imports numba).

Each kernel does a job that numpy cannot vectorise without a large memory
blow-up or a sequential dependency, and each has a plain-numpy reference
(``*_reference``) that the tests compare it with.

PIV kernels carry the prefix ``piv_``; synthetic-image kernels ``synth_``.
"""

from __future__ import annotations

import contextlib
import math
import os

# OpenMP (numba's threading layer here) keeps an idle worker thread spinning after every parallel kernel; on two
# cores it then competes with scipy.fft's own threads, which do most of a pair's work. Measured (2048² fast, two
# threads): 130 ms of CPU per pair with spinning, 82 ms without (one thread: 82 ms); 512² balanced 42 -> 20 ms.
# libgomp reads this when numba first starts its pool; a value the user set is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numba
import numpy as np

# ----------------------------------------------------------------------------- synthetic images


@numba.njit(cache=True, nogil=True)
def _synth_splat(h, w, x, y, amp, sigma, radius, out):
    s2 = math.sqrt(2.0) * sigma
    k = 2 * radius + 1
    ex = np.empty(k)
    ey = np.empty(k)
    for i in range(x.size):
        cx = int(math.floor(x[i] + 0.5)) - radius  # noqa: RUF046 (numba typing)
        cy = int(math.floor(y[i] + 0.5)) - radius  # noqa: RUF046 (numba typing)
        if cx + k <= 0 or cy + k <= 0 or cx >= w or cy >= h:
            continue
        for j in range(k):
            px = cx + j
            ex[j] = 0.5 * (math.erf((px + 0.5 - x[i]) / s2) - math.erf((px - 0.5 - x[i]) / s2))
            py = cy + j
            ey[j] = 0.5 * (math.erf((py + 0.5 - y[i]) / s2) - math.erf((py - 0.5 - y[i]) / s2))
        for jy in range(k):
            py = cy + jy
            if py < 0 or py >= h:
                continue
            a = amp[i] * ey[jy]
            for jx in range(k):
                px = cx + jx
                if 0 <= px < w:
                    out[py, px] += a * ex[jx]


def synth_splat_gaussians(
    shape: tuple[int, int], x: np.ndarray, y: np.ndarray, amp: np.ndarray, sigma_px: float
) -> np.ndarray:
    """Add pixel-integrated Gaussian spots into a zero float64 image.

    Parameters
    ----------
    shape : tuple of int
        ``(rows, cols)``.
    x, y, amp : numpy.ndarray
        Spot centres (px; pixel ``j`` covers ``[j-0.5, j+0.5)``) and integrated brightness.
    sigma_px : float
        Gaussian sigma, px.

    Returns
    -------
    numpy.ndarray
        float64 image of ``shape``.
    """
    out = np.zeros(shape, np.float64)
    radius = int(np.ceil(3.5 * sigma_px))
    _synth_splat(
        int(shape[0]), int(shape[1]), np.ascontiguousarray(x, np.float64), np.ascontiguousarray(y, np.float64),
        np.ascontiguousarray(amp, np.float64), float(sigma_px), radius, out,
    )
    return out


def synth_splat_gaussians_reference(
    shape: tuple[int, int], x: np.ndarray, y: np.ndarray, amp: np.ndarray, sigma_px: float
) -> np.ndarray:
    """Plain-numpy reference of `synth_splat_gaussians` (bincount of every spot's patch)."""
    from scipy.special import erf

    h, w = shape
    r = int(np.ceil(3.5 * sigma_px))
    offs = np.arange(-r, r + 1)
    s2 = np.sqrt(2.0) * sigma_px
    x, y, amp = (np.asarray(t, float).ravel() for t in (x, y, amp))
    cx = np.floor(x + 0.5).astype(np.int64)[:, None] + offs
    cy = np.floor(y + 0.5).astype(np.int64)[:, None] + offs
    ex = 0.5 * (erf((cx + 0.5 - x[:, None]) / s2) - erf((cx - 0.5 - x[:, None]) / s2))
    ey = 0.5 * (erf((cy + 0.5 - y[:, None]) / s2) - erf((cy - 0.5 - y[:, None]) / s2))
    wgt = ey[:, :, None] * ex[:, None, :] * amp[:, None, None]
    yy = np.broadcast_to(cy[:, :, None], wgt.shape)
    xx = np.broadcast_to(cx[:, None, :], wgt.shape)
    ok = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
    return np.bincount(yy[ok] * w + xx[ok], weights=wgt[ok], minlength=h * w).reshape(h, w)


# ----------------------------------------------------------------------------- PIV


@numba.njit(cache=True, nogil=True, parallel=True, fastmath={"reassoc"})
def _piv_zncc(a, b, y0, x0, dy, dx, window, out):
    # row slices (no 2-D index arithmetic) and reassociated sums: the loops vectorise
    h, w = a.shape
    for i in numba.prange(y0.size):
        ya, xa = y0[i], x0[i]
        yb, xb = ya + dy[i], xa + dx[i]
        # the part of the window whose shifted pixels stay inside b
        r0 = max(0, -yb)
        r1 = min(window, h - yb)
        c0 = max(0, -xb)
        c1 = min(window, w - xb)
        n = (r1 - r0) * (c1 - c0)
        if r1 <= r0 or c1 <= c0 or 2 * n < window * window:
            out[i] = np.nan
            continue
        sa = 0.0
        sb = 0.0
        for r in range(r0, r1):
            ra = a[ya + r, xa + c0 : xa + c1]
            rb = b[yb + r, xb + c0 : xb + c1]
            for c in range(c1 - c0):
                sa += ra[c]
                sb += rb[c]
        ma = sa / n
        mb = sb / n
        sab = 0.0
        saa = 0.0
        sbb = 0.0
        for r in range(r0, r1):
            ra = a[ya + r, xa + c0 : xa + c1]
            rb = b[yb + r, xb + c0 : xb + c1]
            for c in range(c1 - c0):
                pa = ra[c] - ma
                pb = rb[c] - mb
                sab += pa * pb
                saa += pa * pa
                sbb += pb * pb
        den = math.sqrt(saa * sbb)
        out[i] = sab / den if den > 0 else np.nan


def piv_window_zncc(
    a: np.ndarray, b: np.ndarray, y0: np.ndarray, x0: np.ndarray, dy: np.ndarray, dx: np.ndarray, window: int
) -> np.ndarray:
    """Zero-normalised cross-correlation of windows of ``a`` with windows of ``b`` at integer offsets.

    Window ``i`` of ``a`` has its top-left corner at ``(y0[i], x0[i])``; it is
    compared with the window of ``b`` whose corner is ``(y0+dy, x0+dx)``, over
    the pixels whose shifted position stays inside ``b``.

    Parameters
    ----------
    a, b : numpy.ndarray
        2-D float32 images of equal shape (finite).
    y0, x0, dy, dx : numpy.ndarray
        int64 arrays of equal length.
    window : int
        Window side, px.

    Returns
    -------
    numpy.ndarray
        float64, one value per window in [-1, 1]; NaN where less than half
        of the shifted window is inside ``b`` or a window has no contrast.
    """
    out = np.empty(len(y0), np.float64)
    _piv_zncc(
        np.ascontiguousarray(a, np.float32), np.ascontiguousarray(b, np.float32),
        *(np.ascontiguousarray(t, np.int64) for t in (y0, x0, dy, dx)), int(window), out,
    )
    return out


def piv_window_zncc_reference(a, b, y0, x0, dy, dx, window) -> np.ndarray:
    """Plain-numpy reference of `piv_window_zncc` (one window at a time, by slicing)."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    h, w = a.shape
    out = np.full(len(y0), np.nan)
    for i in range(len(y0)):
        ya, xa, yb, xb = y0[i], x0[i], y0[i] + dy[i], x0[i] + dx[i]
        r0, r1 = max(0, -yb), min(window, h - yb)
        c0, c1 = max(0, -xb), min(window, w - xb)
        if r1 <= r0 or c1 <= c0 or 2 * (r1 - r0) * (c1 - c0) < window * window:
            continue
        pa = a[ya + r0 : ya + r1, xa + c0 : xa + c1]
        pb = b[yb + r0 : yb + r1, xb + c0 : xb + c1]
        pa, pb = pa - pa.mean(), pb - pb.mean()
        den = np.sqrt((pa**2).sum() * (pb**2).sum())
        if den > 0:
            out[i] = (pa * pb).sum() / den
    return out


@numba.njit(cache=True, nogil=True, parallel=True, fastmath={"reassoc"})
def _piv_centred_windows(img, r0, c0, window, out, energy):
    ny, nx = r0.shape
    n = window * window
    for i in numba.prange(ny):
        for j in range(nx):
            r, c = r0[i, j], c0[i, j]
            s = 0.0
            for p in range(window):
                src = img[r + p, c : c + window]
                for q in range(window):
                    s += src[q]
            m = np.float32(s / n)
            e = 0.0
            for p in range(window):
                src = img[r + p, c : c + window]
                dst = out[i, j, p]
                for q in range(window):
                    x = src[q] - m
                    dst[q] = x
                    e += x * x
            energy[i, j] = e


def piv_centred_windows(img: np.ndarray, r0: np.ndarray, c0: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Copies of the windows of ``img`` with top-left corners ``(r0, c0)``, each minus its mean, and their energies.

    One pass over each window for its mean and one for the mean-free copy and ``sum (x - mean)²``
    (what `numpy` does in three: the fancy-indexed copy, the mean, the centred copy).

    Parameters
    ----------
    img : numpy.ndarray
        2-D float32 image (finite).
    r0, c0 : numpy.ndarray
        int64 ``(ny, nx)`` corners; every window must lie inside ``img``.
    window : int
        Window side, px.

    Returns
    -------
    windows : numpy.ndarray
        float32 ``(ny, nx, window, window)``.
    energy : numpy.ndarray
        float32 ``(ny, nx)``.
    """
    r0 = np.ascontiguousarray(r0, np.int64)
    c0 = np.ascontiguousarray(c0, np.int64)
    h, w = img.shape
    if r0.size and (r0.min() < 0 or c0.min() < 0 or r0.max() > h - window or c0.max() > w - window):
        raise ValueError("every window must lie inside the image")
    out = np.empty((*r0.shape, window, window), np.float32)
    energy = np.empty(r0.shape, np.float64)
    _piv_centred_windows(np.ascontiguousarray(img, np.float32), r0, c0, int(window), out, energy)
    return out, energy.astype(np.float32)


def piv_centred_windows_reference(img, r0, c0, window) -> tuple[np.ndarray, np.ndarray]:
    """Plain-numpy reference of `piv_centred_windows` (fancy indexing of a sliding-window view)."""
    win = np.lib.stride_tricks.sliding_window_view(np.asarray(img, np.float32), (window, window))[r0, c0]
    mean = win.mean(axis=(-2, -1), keepdims=True, dtype=np.float64).astype(np.float32)
    c = win - mean
    return c, np.einsum("...ij,...ij->...", c, c, dtype=np.float64).astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _piv_fill(u, v, known, fillable, max_sweeps):
    ny, nx = u.shape
    new_known = known.copy()
    for _ in range(max_sweeps):
        changed = 0
        for i in range(ny):
            for j in range(nx):
                if known[i, j] or not fillable[i, j]:
                    continue
                su = 0.0
                sv = 0.0
                n = 0
                for di in range(-1, 2):
                    for dj in range(-1, 2):
                        ii = i + di
                        jj = j + dj
                        if (di != 0 or dj != 0) and 0 <= ii < ny and 0 <= jj < nx and known[ii, jj]:
                            su += u[ii, jj]
                            sv += v[ii, jj]
                            n += 1
                if n > 0:
                    u[i, j] = su / n
                    v[i, j] = sv / n
                    new_known[i, j] = True
                    changed += 1
        known[:, :] = new_known
        if changed == 0:
            break


def piv_fill_invalid(
    u: np.ndarray, v: np.ndarray, known: np.ndarray, fillable: np.ndarray, *, max_sweeps: int = 1000
) -> tuple[np.ndarray, np.ndarray]:
    """Fill unknown vectors by the mean of their known 8-neighbours, sweep after sweep.

    Each sweep fills every unknown, fillable cell that has at least one known
    neighbour (values from the previous sweep only, so the result does not
    depend on the scan order); it stops when nothing changes.

    Parameters
    ----------
    u, v : numpy.ndarray
        2-D fields (values where ``known`` is False are ignored).
    known : numpy.ndarray
        Bool, True where the vector is trusted.
    fillable : numpy.ndarray
        Bool, True where an unknown vector may be filled (e.g. inside the mask).
    max_sweeps : int
        Upper bound on sweeps.

    Returns
    -------
    tuple of numpy.ndarray
        Filled float32 ``(u, v)``; cells that could not be reached stay NaN.
    """
    uu = np.where(known, u, np.nan).astype(np.float64)
    vv = np.where(known, v, np.nan).astype(np.float64)
    _piv_fill(uu, vv, np.array(known, dtype=np.bool_), np.ascontiguousarray(fillable, np.bool_), int(max_sweeps))
    return uu.astype(np.float32), vv.astype(np.float32)


def piv_fill_invalid_reference(u, v, known, fillable, *, max_sweeps: int = 1000):
    """Plain-numpy reference of `piv_fill_invalid` (the same sweeps, vectorised)."""
    known = np.array(known, bool)
    uu = np.where(known, u, 0.0).astype(np.float64)
    vv = np.where(known, v, 0.0).astype(np.float64)
    for _ in range(max_sweeps):
        k = np.pad(known, 1).astype(np.float64)
        pu = np.pad(uu * known, 1)
        pv = np.pad(vv * known, 1)
        ny, nx = known.shape
        n = sum(k[1 + di : 1 + di + ny, 1 + dj : 1 + dj + nx] for di in (-1, 0, 1) for dj in (-1, 0, 1)) - known
        su = sum(pu[1 + di : 1 + di + ny, 1 + dj : 1 + dj + nx] for di in (-1, 0, 1) for dj in (-1, 0, 1)) - uu * known
        sv = sum(pv[1 + di : 1 + di + ny, 1 + dj : 1 + dj + nx] for di in (-1, 0, 1) for dj in (-1, 0, 1)) - vv * known
        new = ~known & np.asarray(fillable, bool) & (n > 0)
        if not new.any():
            break
        uu = np.where(new, su / np.maximum(n, 1), uu)
        vv = np.where(new, sv / np.maximum(n, 1), vv)
        known = known | new
    uu[~known] = np.nan
    vv[~known] = np.nan
    return uu.astype(np.float32), vv.astype(np.float32)


@numba.njit(cache=True, nogil=True, inline="always")
def _cr_weights(t):
    # Catmull-Rom (Keys a = -0.5) weights for taps at -1, 0, 1, 2
    t2 = t * t
    t3 = t2 * t
    return (
        -0.5 * t3 + t2 - 0.5 * t,
        1.5 * t3 - 2.5 * t2 + 1.0,
        -1.5 * t3 + 2.0 * t2 + 0.5 * t,
        0.5 * t3 - 0.5 * t2,
    )


@numba.njit(cache=True, nogil=True, inline="always")
def _bs_weights(t):
    # cubic B-spline weights for taps at -1, 0, 1, 2 (applied to prefiltered coefficients)
    s = 1.0 - t
    t2 = t * t
    return (
        s * s * s / 6.0,
        (3.0 * t2 * t - 6.0 * t2 + 4.0) / 6.0,
        (-3.0 * t2 * t + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
        t2 * t / 6.0,
    )


@numba.njit(cache=True, nogil=True, inline="always")
def _mirror(i, n):
    # reflect-101 index (the boundary of the B-spline prefilter): -1 -> 1, n -> n - 2
    if i < 0:
        i = -i
    if i > n - 1:
        i = 2 * (n - 1) - i
    return min(max(i, 0), n - 1)


@numba.njit(cache=True, nogil=True, parallel=True)
def _piv_warp(img, gu, gv, gx0, gy0, sx, sy, bspline, fill, out):
    h, w = img.shape
    gny, gnx = gu.shape
    for r in numba.prange(h):
        fy = (r - gy0) / sy
        iy = min(max(int(math.floor(fy)), 0), gny - 2)  # noqa: RUF046 (numba typing)
        ty = fy - iy
        for c in range(w):
            fx = (c - gx0) / sx
            ix = min(max(int(math.floor(fx)), 0), gnx - 2)  # noqa: RUF046 (numba typing)
            tx = fx - ix
            du = (1 - ty) * ((1 - tx) * gu[iy, ix] + tx * gu[iy, ix + 1]) + ty * (
                (1 - tx) * gu[iy + 1, ix] + tx * gu[iy + 1, ix + 1]
            )
            dv = (1 - ty) * ((1 - tx) * gv[iy, ix] + tx * gv[iy, ix + 1]) + ty * (
                (1 - tx) * gv[iy + 1, ix] + tx * gv[iy + 1, ix + 1]
            )
            px = c + du
            py = r + dv
            if px < -0.5 or py < -0.5 or px > w - 0.5 or py > h - 0.5:
                out[r, c] = fill
                continue
            jx = int(math.floor(px))  # noqa: RUF046 (numba typing)
            jy = int(math.floor(py))  # noqa: RUF046 (numba typing)
            if bspline:
                wx0, wx1, wx2, wx3 = _bs_weights(px - jx)
                wy0, wy1, wy2, wy3 = _bs_weights(py - jy)
            else:
                wx0, wx1, wx2, wx3 = _cr_weights(px - jx)
                wy0, wy1, wy2, wy3 = _cr_weights(py - jy)
            acc = 0.0
            for k in range(4):
                yy = _mirror(jy - 1 + k, h)
                wy = wy0 if k == 0 else (wy1 if k == 1 else (wy2 if k == 2 else wy3))
                x0 = _mirror(jx - 1, w)
                x1 = _mirror(jx, w)
                x2 = _mirror(jx + 1, w)
                x3 = _mirror(jx + 2, w)
                acc += wy * (wx0 * img[yy, x0] + wx1 * img[yy, x1] + wx2 * img[yy, x2] + wx3 * img[yy, x3])
            out[r, c] = acc


def piv_warp_cubic(
    img: np.ndarray,
    gu: np.ndarray,
    gv: np.ndarray,
    *,
    x0: float,
    y0: float,
    step_x: float,
    step_y: float,
    bspline: bool = False,
    fill: float = 0.0,
) -> np.ndarray:
    """Warp ``img`` backwards by a grid field: ``out(r, c) = img(r + v(r, c), c + u(r, c))``.

    The field is interpolated bilinearly from the grid ``gu``, ``gv`` (node
    ``(i, j)`` at column ``x0 + j*step_x``, row ``y0 + i*step_y``; linear
    extrapolation beyond the outer nodes), and the image is sampled with
    Catmull-Rom cubic convolution (it reproduces linear and quadratic
    intensity exactly, unlike OpenCV's a = -0.75 cubic). Samples that fall
    outside the frame (beyond half a pixel) get ``fill``; the taps of samples
    near the edge mirror the frame (reflect-101, as the B-spline prefilter).
    With ``bspline=True`` the taps are cubic B-spline weights and ``img`` must
    hold B-spline coefficients (``scipy.ndimage.spline_filter(img, order=3)``).

    Parameters
    ----------
    img : numpy.ndarray
        2-D float32 image (finite).
    gu, gv : numpy.ndarray
        Grid displacement, px, at least 2 x 2 nodes.
    x0, y0, step_x, step_y : float
        Grid geometry, px.

    Returns
    -------
    numpy.ndarray
        float32 image of the same shape.
    """
    out = np.empty(img.shape, np.float32)
    _piv_warp(
        np.ascontiguousarray(img, np.float32), np.ascontiguousarray(gu, np.float64),
        np.ascontiguousarray(gv, np.float64), float(x0), float(y0), float(step_x), float(step_y), bool(bspline),
        float(fill), out,
    )
    return out


def _cr_weights_np(t: np.ndarray) -> list[np.ndarray]:
    t2, t3 = t * t, t * t * t
    return [-0.5 * t3 + t2 - 0.5 * t, 1.5 * t3 - 2.5 * t2 + 1.0, -1.5 * t3 + 2.0 * t2 + 0.5 * t, 0.5 * t3 - 0.5 * t2]


def _bs_weights_np(t: np.ndarray) -> list[np.ndarray]:
    s, t2 = 1.0 - t, t * t
    return [s**3 / 6.0, (3 * t2 * t - 6 * t2 + 4) / 6.0, (-3 * t2 * t + 3 * t2 + 3 * t + 1) / 6.0, t2 * t / 6.0]


def piv_warp_cubic_reference(img, gu, gv, *, x0, y0, step_x, step_y, bspline=False, fill=0.0) -> np.ndarray:
    """Plain-numpy reference of `piv_warp_cubic`."""
    img = np.asarray(img, np.float64)
    h, w = img.shape
    gny, gnx = gu.shape
    fy = (np.arange(h) - y0) / step_y
    fx = (np.arange(w) - x0) / step_x
    iy = np.clip(np.floor(fy).astype(int), 0, gny - 2)
    ix = np.clip(np.floor(fx).astype(int), 0, gnx - 2)
    ty = (fy - iy)[:, None]
    tx = (fx - ix)[None, :]
    iy, ix = iy[:, None], ix[None, :]

    def bil(g):
        g = np.asarray(g, np.float64)
        return (1 - ty) * ((1 - tx) * g[iy, ix] + tx * g[iy, ix + 1]) + ty * (
            (1 - tx) * g[iy + 1, ix] + tx * g[iy + 1, ix + 1]
        )

    py = np.arange(h)[:, None] + bil(gv)
    px = np.arange(w)[None, :] + bil(gu)
    jy, jx = np.floor(py).astype(int), np.floor(px).astype(int)
    weights = _bs_weights_np if bspline else _cr_weights_np
    wy, wx = weights(py - jy), weights(px - jx)
    out = np.zeros((h, w))
    def mirror(i, n):
        i = np.abs(i)
        return np.clip(np.where(i > n - 1, 2 * (n - 1) - i, i), 0, n - 1)

    for ky in range(4):
        yy = mirror(jy - 1 + ky, h)
        for kx in range(4):
            xx = mirror(jx - 1 + kx, w)
            out += wy[ky] * wx[kx] * img[yy, xx]
    outside = (px < -0.5) | (py < -0.5) | (px > w - 0.5) | (py > h - 0.5)
    out[outside] = fill
    return out.astype(np.float32)


@numba.njit(cache=True, nogil=True, parallel=True, fastmath={"reassoc"})
def _piv_block_moments(img, off, r0, c0, st, out, centred):
    nby, nbx = out.shape[1], out.shape[2]
    for bi in numba.prange(nby):
        for bj in range(nbx):
            s1 = 0.0
            s2 = 0.0
            for r in range(bi * st, (bi + 1) * st):
                src = img[r0 + r, c0 + bj * st : c0 + (bj + 1) * st]
                dst = centred[r, bj * st : (bj + 1) * st]
                for c in range(st):
                    x = src[c] - off
                    dst[c] = x
                    s1 += x
                    s2 += x * x
            out[0, bi, bj] = s1
            out[1, bi, bj] = s2


def piv_block_moments(
    img: np.ndarray, off: float, r0: int, c0: int, nby: int, nbx: int, step: int
) -> tuple[np.ndarray, np.ndarray]:
    """``x = img - off`` over ``nby*step`` x ``nbx*step`` pixels from ``(r0, c0)``, and its block sums of x and x².

    One pass: the offset frame (what the FFT transforms) and the sums of ``x`` and ``x²`` over every
    ``step`` x ``step`` block (the windows' means and energies).

    Returns
    -------
    sums : numpy.ndarray
        float64 ``(2, nby, nbx)``.
    centred : numpy.ndarray
        float32 ``(nby*step, nbx*step)``: ``img[r0:, c0:] - off``.
    """
    out = np.empty((2, nby, nbx), np.float64)
    centred = np.empty((nby * step, nbx * step), np.float32)
    _piv_block_moments(np.ascontiguousarray(img, np.float32), np.float32(off), int(r0), int(c0), int(step), out,
                       centred)
    return out, centred


def piv_block_moments_reference(img, off, r0, c0, nby, nbx, step) -> np.ndarray:
    """Plain-numpy reference of `piv_block_moments` (reshaped sums in float64)."""
    x = np.asarray(img, np.float32)[r0 : r0 + nby * step, c0 : c0 + nbx * step] - np.float32(off)
    x64 = x.astype(np.float64)
    return np.stack([f.reshape(nby, step, nbx, step).sum(axis=(1, 3)) for f in (x64, x64 * x64)]), x


@numba.njit(cache=True, nogil=True, parallel=True)
def _piv_cross_spectrum(fb, fa, half_shift):
    n, h, w = fb.shape
    for k in numba.prange(n):
        for i in range(h):
            for j in range(w):
                p = fb[k, i, j] * fa[k, i, j].conjugate()
                fb[k, i, j] = -p if half_shift and (i + j) % 2 else p


def piv_cross_spectrum(fb: np.ndarray, fa: np.ndarray, half_shift: bool) -> np.ndarray:
    """``fb * conj(fa)`` in place in ``fb``, times ``(-1)^(i+j)`` when ``half_shift`` (complex64, one pass).

    The sign puts zero lag at the middle of the inverse transform (a shift by half the period).

    Parameters
    ----------
    fb, fa : numpy.ndarray
        C-contiguous complex64 ``(n, rows, cols)`` spectra.
    half_shift : bool
        Multiply entry ``(i, j)`` by ``(-1)^(i+j)``.

    Returns
    -------
    numpy.ndarray
        ``fb``.
    """
    if not (fb.flags.c_contiguous and fb.dtype == np.complex64):
        raise ValueError("fb must be a C-contiguous complex64 array (it is written in place)")
    _piv_cross_spectrum(fb, np.ascontiguousarray(fa, np.complex64), bool(half_shift))
    return fb


def piv_cross_spectrum_reference(fb, fa, half_shift) -> np.ndarray:
    """Plain-numpy reference of `piv_cross_spectrum` (a new array)."""
    out = fb * np.conj(fa)
    if half_shift:
        i, j = np.indices(fb.shape[-2:])
        out = out * np.where((i + j) % 2, -1, 1).astype(np.float32)
    return out


@numba.njit(cache=True, nogil=True)
def _piv_peak_neighbourhood(corr, iy, ix, exclude, stencil):
    n, w, _ = corr.shape
    for k in range(n):
        py, px = iy[k], ix[k]
        for a in range(3):
            r = (py - 1 + a) % w
            for b in range(3):
                stencil[k, a, b] = corr[k, r, (px - 1 + b) % w]
        for a in range(-exclude, exclude + 1):
            r = (py + a) % w
            for b in range(-exclude, exclude + 1):
                corr[k, r, (px + b) % w] = -np.inf


def piv_peaks(corr: np.ndarray, exclude: int) -> tuple[np.ndarray, ...]:
    """Highest value of each correlation plane, its 3 x 3 neighbourhood and the highest value away from it.

    The maxima by ``numpy.argmax`` and ``max`` (vectorised); the neighbourhoods (a few values per
    plane, which numpy could only reach by fancy indexing) by a kernel.

    Parameters
    ----------
    corr : numpy.ndarray
        float32 C-contiguous ``(n, w, w)`` planes (circular: neighbourhoods wrap around); overwritten:
        the ``(2*exclude+1)²`` neighbourhood of each peak is set to ``-inf``.
    exclude : int
        Half-width of the neighbourhood of the peak left out of the second peak.

    Returns
    -------
    iy, ix : numpy.ndarray
        int64 row and column of the first maximum (of the first NaN, as ``numpy.argmax``).
    stencil : numpy.ndarray
        float32 ``(n, 3, 3)``, the values around it.
    second : numpy.ndarray
        float32, the maximum outside the neighbourhood.
    """
    n, w, _ = corr.shape
    flat = corr.reshape(n, w * w)  # a view (C-contiguous), so the kernel's writes are seen by max below
    iy, ix = np.divmod(np.argmax(flat, axis=1), w)
    stencil = np.empty((n, 3, 3), np.float32)
    _piv_peak_neighbourhood(corr, iy, ix, int(exclude), stencil)
    return iy, ix, stencil, flat.max(axis=1)


def piv_peaks_reference(corr, exclude) -> tuple[np.ndarray, ...]:
    """Plain-numpy reference of `piv_peaks` (argmax, fancy indexing, the neighbourhood set to -inf)."""
    n, w, _ = corr.shape
    flat = corr.reshape(n, w * w)
    iy, ix = np.divmod(np.argmax(flat, axis=1), w)
    rows = np.arange(n)[:, None]
    offs = np.arange(-1, 2)
    yy, xx = (iy[:, None] + offs) % w, (ix[:, None] + offs) % w
    stencil = corr[rows[:, :, None], yy[:, :, None], xx[:, None, :]]
    e = np.arange(-exclude, exclude + 1)
    ey, ex = (iy[:, None] + e) % w, (ix[:, None] + e) % w
    corr[rows[:, :, None], ey[:, :, None], ex[:, None, :]] = -np.inf
    return iy, ix, stencil, flat.max(axis=1)


@numba.njit(cache=True, nogil=True, inline="always")
def _median_of(buf, k):
    # median of buf[:k] (sorted in place by insertion; k <= 8), NaN when k == 0
    for i in range(1, k):
        x = buf[i]
        j = i - 1
        while j >= 0 and buf[j] > x:
            buf[j + 1] = buf[j]
            j -= 1
        buf[j + 1] = x
    if k == 0:
        return np.nan
    return 0.5 * (buf[(k - 1) // 2] + buf[k // 2])


@numba.njit(cache=True, nogil=True)
def _piv_neighbour_median(f, med, res, count):
    ny, nx = f.shape
    p = np.full((ny + 2, nx + 2), np.nan)
    for i in range(ny):
        for j in range(nx):
            p[i + 1, j + 1] = f[i, j]
    three = np.float32(3.0)
    two = np.float32(2.0)
    if ny > 2:
        for j in range(nx):
            p[0, j + 1] = three * f[1, j] - two * f[2, j]
            p[ny + 1, j + 1] = three * f[ny - 2, j] - two * f[ny - 3, j]
    if nx > 2:
        for i in range(ny):
            p[i + 1, 0] = three * f[i, 1] - two * f[i, 2]
            p[i + 1, nx + 1] = three * f[i, nx - 2] - two * f[i, nx - 3]
    buf = np.empty(8)
    for i in range(ny):
        for j in range(nx):
            k = 0
            for di in range(3):
                for dj in range(3):
                    if di == 1 and dj == 1:
                        continue
                    x = p[i + di, j + dj]
                    if math.isfinite(x):
                        buf[k] = x
                        k += 1
            count[i, j] = k
            m = _median_of(buf, k)
            med[i, j] = m
            kr = 0
            for di in range(3):
                for dj in range(3):
                    if di == 1 and dj == 1:
                        continue
                    x = abs(p[i + di, j + dj] - m)
                    if math.isfinite(x):
                        buf[kr] = x
                        kr += 1
            res[i, j] = _median_of(buf, kr)


def piv_neighbour_median(f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median of the finite 8-neighbours of each vector, the median of their residuals, and their count.

    Neighbours beyond the edge are extrapolated linearly from the next two rows/columns (not from
    the vector itself), so a gradient does not fail the median test at the frame edge; corners have none.

    Parameters
    ----------
    f : numpy.ndarray
        2-D float32 field, NaN where there is no vector.

    Returns
    -------
    med, res : numpy.ndarray
        float64, NaN where no neighbour is finite.
    count : numpy.ndarray
        int64, finite neighbours.
    """
    f = np.ascontiguousarray(f, np.float32)
    med = np.empty(f.shape, np.float64)
    res = np.empty(f.shape, np.float64)
    count = np.empty(f.shape, np.int64)
    _piv_neighbour_median(f, med, res, count)
    return med, res, count


def nanmedian_last(a: np.ndarray) -> np.ndarray:
    """``nanmedian`` along the last axis without warnings (NaN where every entry is NaN)."""
    s = np.sort(a, axis=-1)  # NaN sort last
    k = np.isfinite(a).sum(axis=-1)
    lo = np.take_along_axis(s, np.maximum((k - 1) // 2, 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(s, np.maximum(k // 2, 0)[..., None], -1)[..., 0]
    return np.where(k > 0, 0.5 * (lo + hi), np.nan)


def piv_neighbour_median_reference(f) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plain-numpy reference of `piv_neighbour_median` (padded copy, stacked neighbours, sorted)."""
    f = np.asarray(f, np.float32)
    ny, nx = f.shape
    p = np.pad(f.astype(np.float64), 1, constant_values=np.nan)
    if ny > 2:
        p[0, 1:-1], p[-1, 1:-1] = 3 * f[1] - 2 * f[2], 3 * f[-2] - 2 * f[-3]
    if nx > 2:
        p[1:-1, 0], p[1:-1, -1] = 3 * f[:, 1] - 2 * f[:, 2], 3 * f[:, -2] - 2 * f[:, -3]
    nb = np.stack(
        [p[1 + di : 1 + di + ny, 1 + dj : 1 + dj + nx] for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj], axis=-1
    )
    med = nanmedian_last(nb)
    with np.errstate(invalid="ignore"):
        res = nanmedian_last(np.abs(nb - med[..., None]))
    return med, res, np.isfinite(nb).sum(axis=-1)


@numba.njit(cache=True, nogil=True, parallel=True)
def _piv_structure_blocks(img, r0, c0, st, out):
    h, w = img.shape
    nby, nbx = out.shape[1], out.shape[2]
    for bi in numba.prange(nby):
        for bj in range(nbx):
            sxx = 0.0
            syy = 0.0
            sxy = 0.0
            for ii in range(st):
                r = 2 * (r0 + bi * st + ii)
                rm = _mirror(r - 1, h)
                rp = _mirror(r + 1, h)
                for jj in range(st):
                    c = 2 * (c0 + bj * st + jj)
                    gx = 0.5 * (img[r, _mirror(c + 1, w)] - img[r, _mirror(c - 1, w)])
                    gy = 0.5 * (img[rp, c] - img[rm, c])
                    sxx += gx * gx
                    syy += gy * gy
                    sxy += gx * gy
            out[0, bi, bj] = sxx
            out[1, bi, bj] = syy
            out[2, bi, bj] = sxy


def piv_structure_blocks(img: np.ndarray, r0: int, c0: int, nby: int, nbx: int, step: int) -> np.ndarray:
    """Block sums of the structure tensor's products, from central differences at every other pixel.

    The gradient is sampled at the pixels ``(2i, 2j)`` (a quarter of them; the frame mirrored
    reflect-101 at its edges); block ``(bi, bj)`` sums ``gx²``, ``gy²`` and ``gx gy`` over the samples
    ``i`` in ``r0 + bi*step ... + step - 1`` and ``j`` likewise from ``c0``.

    Parameters
    ----------
    img : numpy.ndarray
        2-D float32 frame (finite).
    r0, c0 : int
        First sample row and column of the first block (in samples, i.e. half the pixel index).
    nby, nbx : int
        Number of blocks along rows and columns.
    step : int
        Block side, samples.

    Returns
    -------
    numpy.ndarray
        float64 ``(3, nby, nbx)``: the sums of ``gx²``, ``gy²``, ``gx gy``.
    """
    out = np.empty((3, nby, nbx), np.float64)
    _piv_structure_blocks(np.ascontiguousarray(img, np.float32), int(r0), int(c0), int(step), out)
    return out


def piv_structure_blocks_reference(img, r0, c0, nby, nbx, step) -> np.ndarray:
    """Plain-numpy reference of `piv_structure_blocks` (padded frame, strided differences, reshaped sums)."""
    img = np.asarray(img, np.float64)
    h, w = img.shape
    p = np.pad(img, 1, mode="reflect")
    gx = 0.5 * (p[1 : h + 1 : 2, 2 : w + 2 : 2] - p[1 : h + 1 : 2, 0:w:2])
    gy = 0.5 * (p[2 : h + 2 : 2, 1 : w + 1 : 2] - p[0:h:2, 1 : w + 1 : 2])
    sl = (slice(r0, r0 + nby * step), slice(c0, c0 + nbx * step))
    return np.stack([(f[sl]).reshape(nby, step, nbx, step).sum(axis=(1, 3)) for f in (gx * gx, gy * gy, gx * gy)])


@numba.njit(cache=True, nogil=True, parallel=True)
def _piv_laplace_diff(img, stride, out):
    for i in numba.prange(out.shape[0]):
        r = 1 + i * stride
        for j in range(out.shape[1]):
            c = 1 + j * stride
            acc = (img[r - 1, c - 1] - 2.0 * img[r - 1, c] + img[r - 1, c + 1]
                   - 2.0 * (img[r, c - 1] - 2.0 * img[r, c] + img[r, c + 1])
                   + img[r + 1, c - 1] - 2.0 * img[r + 1, c] + img[r + 1, c + 1])
            out[i, j] = abs(acc)


def piv_laplace_diff(img: np.ndarray, stride: int) -> np.ndarray:
    """``|img * L|`` (``L`` = [1, -2, 1]^T [1, -2, 1], Immerkaer's mask) at the pixels ``(1 + i*stride, 1 + j*stride)``.

    Parameters
    ----------
    img : numpy.ndarray
        2-D float32 frame, at least 3 x 3.
    stride : int
        Sample spacing, px.

    Returns
    -------
    numpy.ndarray
        float32 ``(ceil((rows-2)/stride), ceil((cols-2)/stride))``.
    """
    h, w = img.shape
    out = np.empty((-(-(h - 2) // stride), -(-(w - 2) // stride)), np.float32)
    _piv_laplace_diff(np.ascontiguousarray(img, np.float32), int(stride), out)
    return out


def piv_laplace_diff_reference(img, stride) -> np.ndarray:
    """Plain-numpy reference of `piv_laplace_diff` (the full 2-D convolution, then every ``stride``-th pixel)."""
    from scipy.signal import convolve2d

    lap = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float64)
    full = np.abs(convolve2d(np.asarray(img, np.float64), lap, mode="valid"))
    return full[::stride, ::stride].astype(np.float32)


# ----------------------------------------------------------------------------- threads


@contextlib.contextmanager
def kernel_threads(n: int):
    """Run the parallel kernels on at most ``n`` threads inside the block (numba's setting is per calling thread)."""
    prev = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(prev)


# ----------------------------------------------------------------------------- start-up


def warm_up() -> float:
    """Load every PIV kernel from numba's cache and start its thread pool, on tiny inputs; returns the seconds taken.

    The first call of a numba function loads it from the cache (or compiles it), and the first
    ``parallel=True`` one also starts the threading layer: ~0.4 s that would otherwise fall on a
    stage's first pair. A worker calls this (e.g. in a background thread) while it waits for work; the
    synthetic-image kernel is left out, no worker uses it.
    """
    import time

    t = time.perf_counter()
    img = np.zeros((8, 8), np.float32)
    idx = np.zeros(1, np.int64)
    piv_warp_cubic(img, np.zeros((2, 2)), np.zeros((2, 2)), x0=0.0, y0=0.0, step_x=4.0, step_y=4.0, bspline=True)
    piv_window_zncc(img, img, idx, idx, idx, idx, 4)
    piv_fill_invalid(img[:2, :2], img[:2, :2], np.ones((2, 2), bool), np.ones((2, 2), bool))
    piv_structure_blocks(img, 0, 0, 2, 2, 2)
    piv_laplace_diff(img, 3)
    piv_peaks(np.zeros((1, 8, 8), np.float32), 2)
    piv_neighbour_median(img[:3, :3])
    piv_block_moments(img, 0.0, 0, 0, 2, 2, 4)
    piv_centred_windows(img, np.zeros((1, 1), np.int64), np.zeros((1, 1), np.int64), 4)
    spec = np.zeros((1, 4, 3), np.complex64)
    piv_cross_spectrum(spec, spec, True)
    return time.perf_counter() - t
