"""Principal strain directions and the three order metrics of a strain field.

``2 theta_p = atan2(2 Exy, Exx - Eyy)`` per window (atan2, so quadrants are not
folded). Windows whose anisotropy ``A = sqrt((Exx - Eyy)^2 + 4 Exy^2)`` is below
a floor have no direction: they are excluded and counted (an isotropic field
would otherwise read perfect order from roundoff or noise). Set the floor from
the measured PIV noise (`analysis.noise.anisotropy_floor`), not as an absolute
number.

The metrics, each named for what it is:

- ``cos2theta`` is the paper's ``C(t) = <cos 2 theta>`` with
  ``theta = 2 theta_p - <2 theta_p>`` (arithmetic mean of the double angles over
  the directed windows). Values in [-1, 1]. Note that the angle is doubled twice:
  ``cos 2 theta = cos(4 theta_p - 2 <2 theta_p>)``; and the arithmetic mean of
  angles that straddle the +-pi cut of atan2 (principal axes near the y axis) is
  not their direction, so C(t) swings between +1 and -1 for a field aligned
  along y with a little noise (docs/numerics.md, "order metrics").
- ``q_abs`` is the paper's ``|Q| = |<exp(i 2 theta)>|`` with that same ``theta``;
  the mean subtraction only rotates Q, so ``q_abs = |<exp(i 4 theta_p)>|``.
- ``nematic_order`` is ``|<exp(i 2 theta_p)>|``, the axis-free nematic order of
  the principal directions (1: one axis everywhere; 0: no common axis).
  ``<cos 2(theta_p - theta_mean)>`` with the circular mean equals it exactly, so
  that form is no separate metric.

For N uniformly random directions both moduli have the noise floor
``E|Q| = sqrt(pi / (4 N))`` (Rayleigh), which `q_noise_floor` returns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value

ROUNDOFF = 1e-9
"""A window whose anisotropy is below this fraction of ``|Exx| + |Eyy|`` is isotropic to roundoff (no direction)."""
CONVENTIONS = ("paper", "axis")
"""``cos2theta``: ``'paper'`` (default, the paper's C(t)) or ``'axis'`` (``<cos 2(theta_p - axis)>``)."""


@dataclass(frozen=True)
class OrderResult:
    """Order of one strain field.

    Attributes
    ----------
    cos2theta : float
        The paper's ``C(t)`` (or the fixed-axis alignment with ``convention='axis'``); NaN if no directed window.
    q_abs : float
        The paper's ``|<exp(i 2 theta)>|`` (``= |<exp(i 4 theta_p)>|``); NaN if none.
    nematic_order : float
        ``|<exp(i 2 theta_p)>|`` over directed windows; NaN if none.
    nematic_order_weighted : float
        Same, each window weighted by its anisotropy.
    theta_mean : float
        Circular mean direction ``arg(<exp(i 2 theta_p)>)/2``, radians in (-pi/2, pi/2].
    n_directed : int
        Windows with a direction.
    n_no_direction : int
        Finite windows below the anisotropy floor (excluded).
    noise_floor : float
        ``sqrt(pi / (4 n_directed))``, the value of ``nematic_order`` and ``q_abs`` for random directions.
    anisotropy_floor : float
        The floor used.
    """

    cos2theta: float
    q_abs: float
    nematic_order: float
    nematic_order_weighted: float
    theta_mean: float
    n_directed: int
    n_no_direction: int
    noise_floor: float
    anisotropy_floor: float

    @property
    def q_abs_noise_floor(self) -> float:
        """Alias of `noise_floor` (the same Rayleigh floor holds for ``q_abs``)."""
        return self.noise_floor

    @property
    def q_abs_weighted(self) -> float:
        """Alias of `nematic_order_weighted` (its name before schema 2)."""
        return self.nematic_order_weighted


def principal_angle2(exx: np.ndarray, eyy: np.ndarray, exy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Double principal angle ``2 theta_p`` (radians, (-pi, pi]) and anisotropy ``sqrt((Exx-Eyy)^2 + 4 Exy^2)``."""
    d = np.asarray(exx, dtype=np.float64) - np.asarray(eyy, dtype=np.float64)
    s = 2.0 * np.asarray(exy, dtype=np.float64)
    return np.arctan2(s, d), np.hypot(d, s)


def q_noise_floor(n: int) -> float:
    """Expected ``|Q|`` of ``n`` uniformly random directions, ``sqrt(pi/(4n))`` (NaN for n = 0)."""
    return float(np.sqrt(np.pi / (4 * n))) if n > 0 else float("nan")


def strain_order(
    exx: np.ndarray,
    eyy: np.ndarray,
    exy: np.ndarray,
    *,
    anisotropy_floor: float = 0.0,
    mask: np.ndarray | None = None,
    convention: str = "paper",
    axis_rad: float = 0.0,
) -> OrderResult:
    """``cos2theta``, ``q_abs`` and ``nematic_order`` of one strain field.

    Parameters
    ----------
    exx, eyy, exy : numpy.ndarray
        Strain components (same shape; NaN where undefined).
    anisotropy_floor : float
        Windows with anisotropy below this have no direction (excluded, counted). Windows
        isotropic to roundoff (`ROUNDOFF`) never have one.
    mask : numpy.ndarray of bool, optional
        Windows to consider (the gel's windows).
    convention : {'paper', 'axis'}
        ``cos2theta`` as the paper's C(t) (default) or against a fixed axis.
    axis_rad : float
        Reference axis for ``convention='axis'`` (0 along +x: +1 all along, -1 all across).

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
    scale = np.abs(np.asarray(exx, np.float64)) + np.abs(np.asarray(eyy, np.float64))
    # below roundoff of the window's own strain an anisotropy is no direction, whatever the floor
    directed = finite & (aniso >= anisotropy_floor) & (aniso > ROUNDOFF * scale) & (aniso > 0)
    n = int(directed.sum())
    n_none = int((finite & ~directed).sum())
    nan = float("nan")
    if n == 0:
        return OrderResult(nan, nan, nan, nan, nan, 0, n_none, nan, float(anisotropy_floor))
    ang = a2[directed]
    w = aniso[directed]
    z = np.exp(1j * ang)
    q = z.mean()
    qw = (w * z).sum() / w.sum()
    theta = ang - ang.mean()
    if convention == "paper":
        c = float(np.cos(2 * theta).mean())
    else:
        c = float(np.cos(ang - 2 * axis_rad).mean())
    return OrderResult(
        cos2theta=c, q_abs=float(abs(np.exp(2j * theta).mean())), nematic_order=float(abs(q)),
        nematic_order_weighted=float(abs(qw)), theta_mean=float(np.angle(q)) / 2, n_directed=n,
        n_no_direction=n_none, noise_floor=q_noise_floor(n), anisotropy_floor=float(anisotropy_floor),
    )


nematic_order = strain_order
"""Former name of `strain_order` (kept for callers; its ``q_abs`` is now the paper's, see the module docstring)."""
