"""Fits the report draws: an exponential rise (free gels), and a strain front in a kymograph.

- `exponential_rise`: ``x(t) = x0 + A (1 - exp(-(t - t0)/tau))`` for ``t >= t0``
  (the paper: free gels rise "approximately exponential[ly]" to a plateau from
  t = 0), least squares with scipy, ``t0`` given (the uncaging, or the stall end).
- `strain_kymograph`: the accumulated strain field averaged over rows, one line
  per frame, along the wall-to-wall axis (columns) of the reference grid.
- `front_speed`: where a contracted region grows from an edge or a seed, its
  width over time; a front exists when the width grows over at least
  ``min_frames`` frames and a line fits it (R^2 >= ``min_r2``). Its speed is
  half the width's slope (two fronts moving apart) or the slope for one front.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize

from gelstream.errors import bad_value


@dataclass(frozen=True)
class RiseFit:
    """``x0 + amplitude (1 - exp(-(t - t0)/tau_s))``; NaN where the fit failed or had too few points."""

    tau_s: float
    tau_se_s: float
    amplitude: float
    x0: float
    t0_s: float
    rel_rms: float
    n: int

    def curve(self, t_s: np.ndarray) -> np.ndarray:
        """The fitted curve at ``t_s`` (``x0`` before ``t0``)."""
        t = np.asarray(t_s, dtype=np.float64)
        return self.x0 + self.amplitude * (1 - np.exp(-np.maximum(t - self.t0_s, 0.0) / self.tau_s))


def exponential_rise(t_s: np.ndarray, x: np.ndarray, *, t0_s: float = 0.0) -> RiseFit:
    """Fit an exponential rise to a plateau over the finite samples at ``t >= t0_s``.

    Parameters
    ----------
    t_s, x : numpy.ndarray
        Times (s) and the series (either sign: contraction is negative strain).
    t0_s : float
        Start of the rise (fixed, not fitted).

    Returns
    -------
    RiseFit
        ``tau_s`` NaN with fewer than 4 points or no rise.
    """
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(x, dtype=np.float64)
    ok = np.isfinite(t) & np.isfinite(y) & (t >= t0_s)
    n = int(ok.sum())
    nan = float("nan")
    if n < 4:
        return RiseFit(nan, nan, nan, nan, float(t0_s), nan, n)
    tt, yy = t[ok] - t0_s, y[ok]
    amp0 = float(np.median(yy[-max(3, n // 10):]) - yy[0])
    if amp0 == 0 or np.ptp(tt) == 0:
        return RiseFit(nan, nan, nan, nan, float(t0_s), nan, n)
    # initial tau: the time the series first reaches 63 % of its rise
    frac = (yy - yy[0]) / amp0
    hit = np.flatnonzero(frac >= 1 - np.exp(-1))
    tau0 = float(max(tt[hit[0]] if len(hit) else np.ptp(tt) / 3, np.ptp(tt) / (10 * n)))

    def model(tq, x0, a, tau):
        return x0 + a * (1 - np.exp(-tq / tau))

    try:
        p, cov = optimize.curve_fit(model, tt, yy, p0=(yy[0], amp0, tau0),
                                    bounds=([-np.inf, -np.inf, 1e-9], [np.inf, np.inf, np.inf]), maxfev=5000)
    except (RuntimeError, ValueError):
        return RiseFit(nan, nan, nan, nan, float(t0_s), nan, n)
    res = yy - model(tt, *p)
    scale = max(abs(p[1]), 1e-300)
    se = float(np.sqrt(cov[2, 2])) if np.all(np.isfinite(cov)) else nan
    return RiseFit(float(p[2]), se, float(p[1]), float(p[0]), float(t0_s), float(np.sqrt(np.mean(res**2)) / scale), n)


def strain_kymograph(fields: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Mean over rows of each frame's field (inside ``mask``): ``(T, nx)``, NaN where a column has no window."""
    f = np.asarray(fields, dtype=np.float64)
    if f.ndim != 3:
        raise bad_value("fields", f.shape, "give a (T, ny, nx) stack of fields")
    if mask is not None:
        f = np.where(np.asarray(mask, bool)[None], f, np.nan)
    fin = np.isfinite(f)
    cnt = fin.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, np.where(fin, f, 0).sum(axis=1) / cnt, np.nan)


@dataclass(frozen=True)
class FrontFit:
    """The contracted width over time and its linear fit (``exists`` False: no front)."""

    exists: bool
    speed_px_per_s: float
    r2: float
    n_frames: int
    threshold: float
    width_px: np.ndarray
    reason: str


def front_speed(kymo: np.ndarray, t_s: np.ndarray, x_px: np.ndarray, *, level: float = 0.5, min_frames: int = 3,
                min_r2: float = 0.8, fronts: int = 2, min_span_s: float = 0.0) -> FrontFit:
    """Speed of a strain front in a kymograph.

    The threshold is ``level`` times the largest |strain| of the last frame's columns (the final
    contracted state); a column counts as contracted where ``|strain|`` exceeds it. The contracted
    width is fitted over the frames where it is strictly between 0 and the full width.

    Parameters
    ----------
    kymo : numpy.ndarray
        ``(T, nx)`` from `strain_kymograph`.
    t_s, x_px : numpy.ndarray
        Times (s) and column positions (px).
    fronts : int
        1 (one front crossing the gel) or 2 (two fronts moving apart from a seed, or in from both walls).
    min_span_s : float
        The partial frames must span at least this long (e.g. half the rise time): in a uniform
        contraction every column crosses the threshold within a few frames of the others, which a
        line also fits.
    """
    k = np.abs(np.asarray(kymo, dtype=np.float64))
    t = np.asarray(t_s, dtype=np.float64)
    x = np.asarray(x_px, dtype=np.float64)
    if fronts not in (1, 2):
        raise bad_value("fronts", fronts, "use 1 or 2")
    nan = float("nan")
    cols = np.isfinite(k).any(axis=0)
    if k.ndim != 2 or len(t) != k.shape[0] or not cols.any() or len(x) != k.shape[1]:
        return FrontFit(False, nan, nan, 0, nan, np.zeros(0), "no kymograph")
    last = next((row for row in k[::-1] if np.isfinite(row).any()), None)
    thr = level * float(np.nanmax(last)) if last is not None else nan
    if not thr > 0:
        return FrontFit(False, nan, nan, 0, thr, np.zeros(len(t)), "no strain")
    dx = float(np.median(np.diff(x))) if len(x) > 1 else 1.0
    with np.errstate(invalid="ignore"):
        width = (k > thr).sum(axis=1) * dx
    full = cols.sum() * dx
    sel = (width > 0) & (width < full) & np.isfinite(t)
    n = int(sel.sum())
    if n < min_frames:
        return FrontFit(False, nan, nan, n, thr, width, f"the contracted width is partial in {n} frames only "
                        f"(< {min_frames}): the gel contracts everywhere at once")
    span = float(np.ptp(t[sel]))
    if span < min_span_s:
        return FrontFit(False, nan, nan, n, thr, width, f"the columns cross the threshold within {span:.3g} s "
                        f"(< {min_span_s:.3g} s, half the rise): the gel contracts everywhere at once")
    p = np.polyfit(t[sel], width[sel], 1)
    pred = np.polyval(p, t[sel])
    ss = float(((width[sel] - width[sel].mean()) ** 2).sum())
    r2 = 1 - float(((width[sel] - pred) ** 2).sum()) / ss if ss > 0 else 0.0
    if not (r2 >= min_r2 and p[0] > 0):
        return FrontFit(False, nan, r2, n, thr, width, f"the contracted width does not grow linearly (R^2 {r2:.2f})")
    return FrontFit(True, float(p[0]) / fronts, r2, n, thr, width, "")
