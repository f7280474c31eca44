"""Spatial gradients of gridded fields by a least-squares plane fit over k x k nodes.

At each node the field is fitted by ``f = a + b*(x - x0) + c*(y - y0)`` over the
k x k neighbourhood centred on it; NaN neighbours are left out, and a fit needs
at least ``min_count`` finite neighbours whose positions are not collinear.
Everything is vectorised: the normal equations are built from masked sums that
`scipy.ndimage.correlate` computes for all nodes at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from gelstream.errors import bad_value


@dataclass(frozen=True)
class Gradient:
    """Plane-fit gradient of one field.

    Attributes
    ----------
    dfdx, dfdy : numpy.ndarray
        Derivatives along columns and rows (per px of grid coordinate), float64, NaN where no fit.
    count : numpy.ndarray
        Finite neighbours used at each node (int).
    """

    dfdx: np.ndarray
    dfdy: np.ndarray
    count: np.ndarray


def default_min_count(k: int) -> int:
    """Smallest count accepted by default: the corner of the grid, ``(k//2 + 1)**2``, at least 3."""
    return max(3, (k // 2 + 1) ** 2)


def _check(k: int, min_count: int | None) -> int:
    if not isinstance(k, (int, np.integer)) or k < 3 or k % 2 == 0:
        raise bad_value("strain_fit_k", k, "use an odd neighbourhood side >= 3 (3, 5, 7)")
    m = default_min_count(int(k)) if min_count is None else int(min_count)
    if not 3 <= m <= k * k:
        raise bad_value("min_count", min_count, f"give between 3 and k*k={k * k} neighbours")
    return m


def _offset_kernels(k: int, dx: float, dy: float) -> dict[str, np.ndarray]:
    h = k // 2
    oy, ox = np.mgrid[-h : h + 1, -h : h + 1].astype(np.float64)
    ox *= dx
    oy *= dy
    return {"1": np.ones((k, k)), "x": ox, "y": oy, "xx": ox * ox, "yy": oy * oy, "xy": ox * oy}


def _corr(a: np.ndarray, kern: np.ndarray) -> np.ndarray:
    # correlate: out[i, j] = sum_m a[i + m] * kern[m]  (offsets of the neighbour relative to the node)
    return ndimage.correlate(a, kern, mode="constant", cval=0.0)


def plane_fit_gradients(
    *fields: np.ndarray,
    dx: float,
    dy: float,
    k: int = 3,
    min_count: int | None = None,
) -> list[Gradient]:
    """Gradients of one or more fields on the same grid by a k x k least-squares plane fit.

    Parameters
    ----------
    *fields : numpy.ndarray
        2-D arrays ``(ny, nx)`` on a regular grid; NaN/inf entries are ignored.
    dx, dy : float
        Grid spacing along columns and rows (any length unit; derivatives are per that unit).
    k : int
        Odd neighbourhood side (3, 5, 7, ...).
    min_count : int, optional
        Finite neighbours required for a fit (default `default_min_count`).

    Returns
    -------
    list of Gradient
        One per field; NaN where fewer than ``min_count`` neighbours or collinear positions.

    Raises
    ------
    ConfigError
        For an even or too small ``k``, a bad ``min_count`` or a non-positive spacing.
    """
    m = _check(k, min_count)
    if not (np.isfinite(dx) and np.isfinite(dy) and dx > 0 and dy > 0):
        raise bad_value("grid spacing (dx, dy)", (dx, dy), "use a grid of at least 2x2 nodes with increasing x and y")
    kern = _offset_kernels(int(k), float(dx), float(dy))
    out: list[Gradient] = []
    cache: dict[bytes, tuple] = {}
    for f in fields:
        f = np.asarray(f, dtype=np.float64)
        if f.ndim != 2:
            raise bad_value("field", f.shape, "give 2-D (ny, nx) arrays")
        w = np.isfinite(f)
        key = np.packbits(w).tobytes() + bytes(str(w.shape), "ascii")
        if key not in cache:
            wf = w.astype(np.float64)
            s = {name: _corr(wf, kk) for name, kk in kern.items()}
            # normal equations of [a, b, c]: [[n, sx, sy], [sx, sxx, sxy], [sy, sxy, syy]]
            n, sx, sy, sxx, syy, sxy = s["1"], s["x"], s["y"], s["xx"], s["yy"], s["xy"]
            # Solve for b, c after eliminating a (centre the offsets on their weighted mean)
            with np.errstate(invalid="ignore", divide="ignore"):
                mx, my = sx / n, sy / n
                cxx = sxx - sx * mx
                cyy = syy - sy * my
                cxy = sxy - sx * my
                det = cxx * cyy - cxy * cxy
                scale = (cxx + cyy) ** 2
                ok = (n >= m) & (det > 1e-9 * scale) & (scale > 0)
            cache[key] = (n, mx, my, cxx, cyy, cxy, det, ok)
        n, mx, my, cxx, cyy, cxy, det, ok = cache[key]
        f0 = np.where(w, f, 0.0)
        sf = _corr(f0, kern["1"])
        sfx = _corr(f0, kern["x"])
        sfy = _corr(f0, kern["y"])
        with np.errstate(invalid="ignore", divide="ignore"):
            cfx = sfx - mx * sf
            cfy = sfy - my * sf
            b = (cfx * cyy - cfy * cxy) / det
            c = (cfy * cxx - cfx * cxy) / det
        b = np.where(ok, b, np.nan)
        c = np.where(ok, c, np.nan)
        out.append(Gradient(dfdx=b, dfdy=c, count=np.rint(n).astype(np.int32)))
    return out
