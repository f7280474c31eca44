"""The paper's active viscoelastic stress model and its activity.

``sigma = G eps + eta d(eps)/dt + zeta exp(-beta t) eps`` per window (paper
defaults G=1, eta=250, zeta=10, beta=0.01), with ``eps`` the accumulated
areal Hencky strain of the window's material point and ``d(eps)/dt`` its step
strain over the frame interval. The active term is zero before uncaging
(``t < 0``). ``activity = <sigma^2>`` over the windows.

Tensor form (``metrics.stress_model.tensor = true``): ``sigma_ij = a(t) eps_ij +
eta d(eps_ij)/dt`` with ``eps_ij`` the accumulated Green-Lagrange tensor of each
material point (the paper's strain tensor) and its rate the change over the
frame interval; ``activity = <sigma:sigma> = <sxx^2 + syy^2 + 2 sxy^2>``. The
moments become ``<eps:eps>``, ``<eps:eps'>``, ``<eps':eps'>`` and everything below
holds unchanged.

Units. Strain is dimensionless and time is in seconds since uncaging, so
``beta`` is per second (the paper's 0.01 means activity halves in 69 s) and
``eta`` is in stress units times seconds (``eta = 250`` weighs a strain rate of
1/250 per s like a unit of strain: a viscous time ``eta/G`` of 250 s). G and
zeta set the stress unit, which is arbitrary ("model units", as in the paper):
activity is in model units squared. To use the paper's parameters with frames
at another interval nothing changes, because rates are per second, not per frame.

Because ``sigma^2 = a^2 eps^2 + 2 a eta eps eps' + eta^2 eps'^2`` with
``a(t) = G + zeta exp(-beta t)``, the activity for *any* parameters follows from
three spatial moments per frame (`StressMoments`), which is what the fit of
(G, eta, zeta, beta) uses.

``t_relax = Pi / (1 - zeta')`` with ``Pi = eta beta / G`` and ``zeta' = zeta/G``
(the paper's Discussion) is dimensionless, in units of ``1/beta``. With the
paper's defaults it is negative (zeta' = 10 > 1): the formula has no positive
relaxation time when activity outweighs elasticity; we return it as it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize

from gelstream.errors import bad_value


def active_factor(t_s: np.ndarray | float, *, G: float, zeta: float, beta_per_s: float) -> np.ndarray:
    """``a(t) = G + zeta exp(-beta t)`` for ``t >= 0``, ``G`` before uncaging."""
    t = np.asarray(t_s, dtype=np.float64)
    return G + np.where(t >= 0, zeta * np.exp(-beta_per_s * np.maximum(t, 0.0)), 0.0)


def stress(
    eps: np.ndarray, eps_rate_per_s: np.ndarray, t_s: float, *,
    G: float = 1.0, eta: float = 250.0, zeta: float = 10.0, beta_per_s: float = 0.01,
) -> np.ndarray:
    """Model stress per window (model units; NaN where the strain is NaN)."""
    a = active_factor(t_s, G=G, zeta=zeta, beta_per_s=beta_per_s)
    return a * np.asarray(eps, dtype=np.float64) + eta * np.asarray(eps_rate_per_s, dtype=np.float64)


def activity(sigma: np.ndarray) -> float:
    """``<sigma^2>`` over the finite windows (NaN if none)."""
    s = np.asarray(sigma, dtype=np.float64)
    fin = np.isfinite(s)
    return float((s[fin] ** 2).mean()) if fin.any() else float("nan")


@dataclass(frozen=True)
class StressMoments:
    """Spatial moments of one frame: ``<eps^2>``, ``<eps eps'>``, ``<eps'^2>`` (eps' per s)."""

    ee: float
    ed: float
    dd: float


def moments(eps: np.ndarray, eps_rate_per_s: np.ndarray) -> StressMoments:
    """Moments over windows where both strain and rate are finite (NaN if none)."""
    e = np.asarray(eps, dtype=np.float64)
    d = np.asarray(eps_rate_per_s, dtype=np.float64)
    ok = np.isfinite(e) & np.isfinite(d)
    if not ok.any():
        return StressMoments(float("nan"), float("nan"), float("nan"))
    e, d = e[ok], d[ok]
    return StressMoments(float((e * e).mean()), float((e * d).mean()), float((d * d).mean()))


def activity_from_moments(
    t_s: np.ndarray, ee: np.ndarray, ed: np.ndarray, dd: np.ndarray, *,
    G: float, eta: float, zeta: float, beta_per_s: float,
) -> np.ndarray:
    """Activity series from the moment series for given parameters (exact, no fields needed)."""
    a = active_factor(t_s, G=G, zeta=zeta, beta_per_s=beta_per_s)
    return a * a * np.asarray(ee) + 2 * a * eta * np.asarray(ed) + eta * eta * np.asarray(dd)


def tensor_activity_and_moments(
    eps: tuple[np.ndarray, np.ndarray, np.ndarray], rate_per_s: tuple[np.ndarray, np.ndarray, np.ndarray],
    t_s: float, *, G: float = 1.0, eta: float = 250.0, zeta: float = 10.0, beta_per_s: float = 0.01,
) -> tuple[float, StressMoments]:
    """Activity ``<sigma:sigma>`` and tensor moments of the tensor model.

    Parameters
    ----------
    eps : tuple of numpy.ndarray
        ``(Exx, Eyy, Exy)`` accumulated strain per window (NaN where undefined or outside the gel).
    rate_per_s : tuple of numpy.ndarray
        Their rates, 1/s.
    t_s : float
        Time since uncaging, s.

    Returns
    -------
    (float, StressMoments)
        NaN activity and moments where no window has both a strain and a rate.
    """
    a = float(active_factor(t_s, G=G, zeta=zeta, beta_per_s=beta_per_s))
    e = [np.asarray(x, dtype=np.float64) for x in eps]
    d = [np.asarray(x, dtype=np.float64) for x in rate_per_s]
    ok = np.ones(np.shape(e[0]), bool)
    for x in (*e, *d):
        ok &= np.isfinite(x)
    nan = float("nan")
    if not ok.any():
        return nan, StressMoments(nan, nan, nan)
    w = (1.0, 1.0, 2.0)  # sigma:sigma = sxx^2 + syy^2 + 2 sxy^2
    e = [x[ok] for x in e]
    d = [x[ok] for x in d]
    sig = [a * ei + eta * di for ei, di in zip(e, d, strict=True)]
    act = float(sum(wi * (s * s).mean() for wi, s in zip(w, sig, strict=True)))
    ee = float(sum(wi * (x * x).mean() for wi, x in zip(w, e, strict=True)))
    ed = float(sum(wi * (x * y).mean() for wi, x, y in zip(w, e, d, strict=True)))
    dd = float(sum(wi * (y * y).mean() for wi, y in zip(w, d, strict=True)))
    return act, StressMoments(ee, ed, dd)


def t_relax(*, G: float = 1.0, eta: float = 250.0, zeta: float = 10.0, beta_per_s: float = 0.01) -> float:
    """``Pi / (1 - zeta')``, dimensionless (units of 1/beta); ``inf`` at ``zeta' = 1``."""
    if not G > 0:
        raise bad_value("G", G, "use a positive elastic modulus")
    pi_ = eta * beta_per_s / G
    zp = zeta / G
    return float("inf") if zp == 1 else pi_ / (1 - zp)


@dataclass(frozen=True)
class DecayFit:
    """Exponential decay ``A exp(-rate t)`` fitted to a positive series.

    Attributes
    ----------
    rate_per_s : float
        Decay rate (positive for decay; NaN with fewer than 3 usable points).
    rate_se_per_s : float
        Its standard error.
    amplitude : float
        ``A``, the value at ``t = 0``.
    n : int
        Points used (finite and positive).
    """

    rate_per_s: float
    rate_se_per_s: float
    amplitude: float
    n: int


def decay_rate(t_s: np.ndarray, values: np.ndarray) -> DecayFit:
    """Fit ``log(values) = log A - rate t`` by least squares over the finite, positive points."""
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(t) & np.isfinite(y) & (y > 0)
    n = int(ok.sum())
    nan = float("nan")
    if n < 3 or np.ptp(t[ok]) == 0:
        return DecayFit(nan, nan, nan, n)
    tt, ly = t[ok], np.log(y[ok])
    res = np.polyfit(tt, ly, 1, full=False, cov=True) if n > 3 else (np.polyfit(tt, ly, 1), None)
    coef, cov = res
    se = float(np.sqrt(cov[0, 0])) if cov is not None else nan
    return DecayFit(rate_per_s=float(-coef[0]), rate_se_per_s=se, amplitude=float(np.exp(coef[1])), n=n)


def decay_rates_around(
    t_s: np.ndarray, values: np.ndarray, t_event_s: float, *, window_s: float | None = None, gap_s: float = 0.0
) -> tuple[DecayFit, DecayFit]:
    """Decay rates of a series before and after an event (e.g. a detachment).

    Parameters
    ----------
    t_s, values : numpy.ndarray
        The series (e.g. ``activity``).
    t_event_s : float
        Time of the event.
    window_s : float, optional
        Only points within this time of the event (default: all).
    gap_s : float
        Leave out points closer than this to the event (the jump itself). After the
        event, the fit starts at the series' maximum at or after the event (the peak).

    Returns
    -------
    (DecayFit, DecayFit)
        Before and after.
    """
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(values, dtype=np.float64)
    w = np.inf if window_s is None else window_s
    before = (t < t_event_s - gap_s) & (t >= t_event_s - w)
    after = (t >= t_event_s + gap_s) & (t <= t_event_s + w)
    if after.any() and np.isfinite(y[after]).any():
        ia = np.flatnonzero(after)
        peak = ia[np.nanargmax(y[ia])]
        after &= t >= t[peak]
    return decay_rate(t[before], y[before]), decay_rate(t[after], y[after])


@dataclass(frozen=True)
class StressFit:
    """Fitted stress-model parameters and the fit's relative RMS residual."""

    G: float
    eta: float
    zeta: float
    beta_per_s: float
    rel_rms: float
    success: bool


def fit_stress_model(
    t_s: np.ndarray, ee: np.ndarray, ed: np.ndarray, dd: np.ndarray, target: np.ndarray, *,
    initial: tuple[float, float, float, float] = (1.0, 250.0, 10.0, 0.01),
) -> StressFit:
    """Fit (G, eta, zeta, beta) so that the model activity matches a target energy series.

    The residual is in log space (the series spans decades); all parameters are
    kept positive.

    Parameters
    ----------
    t_s : numpy.ndarray
        Times since uncaging.
    ee, ed, dd : numpy.ndarray
        Moment series (`moments` per frame).
    target : numpy.ndarray
        Energy to match (e.g. the simulation's stretch + bend energy), same length.
    initial : tuple
        Starting (G, eta, zeta, beta_per_s).

    Returns
    -------
    StressFit
    """
    t, ee, ed, dd, y = (np.asarray(a, dtype=np.float64) for a in (t_s, ee, ed, dd, target))
    ok = np.isfinite(t) & np.isfinite(ee) & np.isfinite(ed) & np.isfinite(dd) & np.isfinite(y) & (y > 0)
    if ok.sum() < 5:
        raise bad_value("target", f"{int(ok.sum())} usable points", "give at least 5 finite, positive samples")
    t, ee, ed, dd, y = t[ok], ee[ok], ed[ok], dd[ok], y[ok]
    ly = np.log(y)

    def resid(p: np.ndarray) -> np.ndarray:
        G, eta, zeta, beta = np.exp(p)
        m = activity_from_moments(t, ee, ed, dd, G=G, eta=eta, zeta=zeta, beta_per_s=beta)
        return np.log(np.maximum(m, 1e-300)) - ly

    p0 = np.log(np.asarray(initial, dtype=np.float64))
    sol = optimize.least_squares(resid, p0, method="trf", x_scale=1.0, xtol=1e-12, ftol=1e-12, gtol=1e-12)
    G, eta, zeta, beta = np.exp(sol.x)
    fitted = activity_from_moments(t, ee, ed, dd, G=G, eta=eta, zeta=zeta, beta_per_s=beta)
    rel = float(np.sqrt(np.mean(((fitted - y) / y) ** 2)))
    return StressFit(float(G), float(eta), float(zeta), float(beta), rel, bool(sol.success))
