"""Principal strain directions and nematic order of a strain field.

``2 theta_p = atan2(2 Exy, Exx - Eyy)`` per window. Windows whose anisotropy
``sqrt((Exx - Eyy)^2 + 4 Exy^2)`` is below a floor have no direction: they are
excluded and counted (an isotropic field would otherwise read ``|Q| = 1``).

- ``q_abs = |<exp(i 2 theta_p)>|`` and a variant weighted by the anisotropy.
- ``cos2theta`` by convention:

  ``"circular"`` (default): ``<cos 2(theta_p - theta_mean)>`` with the circular
  mean ``theta_mean = arg(Q)/2``. Note the identity
  ``<cos(2 theta_p - arg Q)> = Re(Q e^{-i arg Q}) = |Q|``: with the circular
  mean this alignment equals ``q_abs`` exactly.

  ``"axis"``: ``<cos 2(theta_p - axis)>`` against a fixed axis (radians, 0 is
  along +x, the wall normal of a pinned gel): +1 all along, -1 all across.

  ``"paper"``: the paper's literal text, ``theta = 2 theta_p - <2 theta_p>``
  with the arithmetic mean, then ``<cos 2 theta>`` (the angle is doubled once
  more; this is what reads ~0 in the paper's figures).

The noise floor of ``|Q|`` for N uniformly random directions is
``E|Q| = sqrt(pi / (4 N))`` (Rayleigh).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value

CONVENTIONS = ("circular", "axis", "paper")


@dataclass(frozen=True)
class OrderResult:
    """Order of one strain field.

    Attributes
    ----------
    q_abs : float
        ``|<exp(i 2 theta_p)>|`` over directed windows (NaN if none).
    q_abs_weighted : float
        Same, each window weighted by its anisotropy.
    cos2theta : float
        Alignment by the chosen convention (NaN if no directed window).
    theta_mean : float
        Circular mean direction ``arg(Q)/2``, radians in (-pi/2, pi/2].
    n_directed : int
        Windows with a direction.
    n_no_direction : int
        Finite windows below the anisotropy floor.
    q_abs_noise_floor : float
        ``sqrt(pi / (4 n_directed))`` (NaN if none).
    """

    q_abs: float
    q_abs_weighted: float
    cos2theta: float
    theta_mean: float
    n_directed: int
    n_no_direction: int
    q_abs_noise_floor: float


def principal_angle2(exx: np.ndarray, eyy: np.ndarray, exy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Double principal angle ``2 theta_p`` (radians) and anisotropy ``sqrt((Exx-Eyy)^2 + 4 Exy^2)``."""
    d = np.asarray(exx, dtype=np.float64) - np.asarray(eyy, dtype=np.float64)
    s = 2.0 * np.asarray(exy, dtype=np.float64)
    return np.arctan2(s, d), np.hypot(d, s)


def q_noise_floor(n: int) -> float:
    """Expected ``|Q|`` of ``n`` uniformly random directions, ``sqrt(pi/(4n))`` (NaN for n = 0)."""
    return float(np.sqrt(np.pi / (4 * n))) if n > 0 else float("nan")


def nematic_order(
    exx: np.ndarray,
    eyy: np.ndarray,
    exy: np.ndarray,
    *,
    anisotropy_floor: float = 1e-4,
    mask: np.ndarray | None = None,
    convention: str = "circular",
    axis_rad: float = 0.0,
) -> OrderResult:
    """Nematic order and alignment of the principal strain directions.

    Parameters
    ----------
    exx, eyy, exy : numpy.ndarray
        Strain components (same shape; NaN where undefined).
    anisotropy_floor : float
        Windows with anisotropy below this have no direction (excluded, counted).
    mask : numpy.ndarray of bool, optional
        Windows to consider (e.g. inside the gel).
    convention : {'circular', 'axis', 'paper'}
        Definition of ``cos2theta`` (see the module docstring).
    axis_rad : float
        Reference axis for ``convention='axis'``.

    Returns
    -------
    OrderResult
    """
    if convention not in CONVENTIONS:
        raise bad_value("convention", convention, f"choose one of {CONVENTIONS}")
    if not anisotropy_floor >= 0:
        raise bad_value("anisotropy_floor", anisotropy_floor, "use a non-negative strain anisotropy")
    a2, aniso = principal_angle2(exx, eyy, exy)
    finite = np.isfinite(aniso)
    if mask is not None:
        finite &= np.asarray(mask, bool)
    directed = finite & (aniso >= anisotropy_floor) & (aniso > 0)
    n = int(directed.sum())
    n_none = int((finite & ~directed).sum())
    nan = float("nan")
    if n == 0:
        return OrderResult(nan, nan, nan, nan, 0, n_none, nan)
    ang = a2[directed]
    w = aniso[directed]
    z = np.exp(1j * ang)
    q = z.mean()
    qw = (w * z).sum() / w.sum()
    arg = float(np.angle(q))
    if convention == "circular":
        c = float(np.cos(ang - arg).mean())
    elif convention == "axis":
        c = float(np.cos(ang - 2 * axis_rad).mean())
    else:
        theta = ang - ang.mean()
        c = float(np.cos(2 * theta).mean())
    return OrderResult(
        q_abs=float(abs(q)), q_abs_weighted=float(abs(qw)), cos2theta=c, theta_mean=arg / 2,
        n_directed=n, n_no_direction=n_none, q_abs_noise_floor=q_noise_floor(n),
    )
