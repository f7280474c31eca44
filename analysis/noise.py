"""The measured PIV noise of a field and the strain noise it implies.

The PIV noise is read from the residuals of the normalised median test (the
validation step): each valid vector against the median of its (up to) 8
neighbours. A smooth flow (a uniform or linear field) leaves no residual, so
what remains is noise: ``sigma_u = 1.4826 median|r| / 1.083``, where 1.083 is
the SD of ``u - median(8 neighbours)`` for white noise of unit SD (measured,
tests/test_noise.py). PIV windows that overlap share pixels, so neighbouring
errors are correlated and this reads low by the amount they share; curvature
of the flow on the scale of one grid step reads as noise.

A k x k least-squares plane fit on a grid of spacing h turns displacement noise
``sigma_u`` (px) into gradient noise ``s = sigma_u / (h sqrt(k^2 (k^2 - 1) / 12))``
per component. The strain anisotropy ``A = sqrt((Exx-Eyy)^2 + (2 Exy)^2)`` of
pure noise is then Rayleigh-distributed with scale ``sqrt(2) s`` (each of the two
components has variance ``2 s^2`` to first order), so a floor of ``n_sd`` times
that scale excludes ``1 - exp(-n_sd^2 / 2)`` of pure-noise windows (86 % at 2).
"""

from __future__ import annotations

import warnings

import numpy as np

from gelstream.errors import bad_value

MEDIAN_RESIDUAL_SD = 1.083
"""SD of ``u - median(8 neighbours)`` for unit white noise (measured on 400 x 400, tests/test_noise.py)."""


def median_residuals(u: np.ndarray, valid: np.ndarray | None = None, *, min_neighbours: int = 3) -> np.ndarray:
    """``u - median(valid 8-neighbours)`` per valid node (NaN where undefined).

    Parameters
    ----------
    u : numpy.ndarray
        One displacement component ``(ny, nx)``.
    valid : numpy.ndarray of bool, optional
        Nodes that count (as centre and as neighbour); default: the finite ones.
    min_neighbours : int
        Valid neighbours a node needs for a residual.
    """
    u = np.asarray(u, dtype=np.float64)
    ok = np.isfinite(u) if valid is None else (np.asarray(valid, bool) & np.isfinite(u))
    a = np.where(ok, u, np.nan)
    ny, nx = a.shape
    p = np.pad(a, 1, constant_values=np.nan)
    nb = np.stack([p[1 + dy : 1 + dy + ny, 1 + dx : 1 + dx + nx]
                   for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)])
    enough = np.isfinite(nb).sum(axis=0) >= min_neighbours
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN neighbourhoods: NaN, excluded below
        med = np.nanmedian(nb, axis=0)
    return np.where(ok & enough, a - med, np.nan)


MAX_NODES = 4096
"""At most this many nodes (a regular subsample) enter the noise estimate: a scalar needs no more."""


def _full_residuals(u: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    """Residuals of the valid nodes whose 8 neighbours are all valid (plain median: no NaN to skip)."""
    u = np.asarray(u, dtype=np.float64)
    ok = np.isfinite(u) if valid is None else (np.asarray(valid, bool) & np.isfinite(u))
    ny, nx = u.shape
    if ny < 3 or nx < 3:
        return np.zeros(0)
    p = np.pad(ok, 1, constant_values=False)
    full = ok.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            full &= p[1 + dy : 1 + dy + ny, 1 + dx : 1 + dx + nx]
    iy, ix = np.nonzero(full)
    if len(iy) > MAX_NODES:
        keep = np.linspace(0, len(iy) - 1, MAX_NODES).astype(np.intp)
        iy, ix = iy[keep], ix[keep]
    nb = np.stack([u[iy + dy, ix + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)])
    return u[iy, ix] - np.median(nb, axis=0)


def piv_noise_px(u: np.ndarray, v: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Displacement noise SD (px) of one PIV field from its median-test residuals (NaN if < 8 residuals).

    Only nodes with all 8 neighbours valid count (the constant 1.083 is for those); with fewer than 8
    such residuals, nodes with at least 3 valid neighbours are used.
    """
    r = np.concatenate([_full_residuals(u, valid), _full_residuals(v, valid)])
    if len(r) < 8:
        r = np.concatenate([median_residuals(u, valid, min_neighbours=3).ravel(),
                            median_residuals(v, valid, min_neighbours=3).ravel()])
        r = r[np.isfinite(r)]
    if len(r) < 8:
        return float("nan")
    return float(1.4826 * np.median(np.abs(r)) / MEDIAN_RESIDUAL_SD)


def gradient_noise_sd(noise_px: float, spacing_px: float, k: int) -> float:
    """SD of one plane-fit gradient component for displacement noise ``noise_px`` on spacing ``spacing_px``."""
    if not (spacing_px > 0):
        raise bad_value("spacing_px", spacing_px, "give the positive PIV grid spacing in px")
    if k < 3 or k % 2 == 0:
        raise bad_value("strain_fit_k", k, "use an odd neighbourhood side >= 3")
    return float(noise_px / (spacing_px * np.sqrt(k * k * (k * k - 1) / 12.0)))


def anisotropy_floor(noise_px: float, spacing_px: float, k: int, *, n_sd: float = 2.0) -> float:
    """Anisotropy floor ``n_sd * sqrt(2) * s`` for the measured noise (NaN noise gives NaN)."""
    if not n_sd >= 0:
        raise bad_value("anisotropy_floor_noise_sd", n_sd, "use a non-negative number of noise SDs, e.g. 2")
    return float(n_sd * np.sqrt(2.0) * gradient_noise_sd(noise_px, spacing_px, k))


def hencky_step_noise_sd(noise_px: float, spacing_px: float, k: int) -> float:
    """SD of the step areal Hencky strain ``0.5 ln J ~ 0.5 (ux + vy)`` from displacement noise alone."""
    return float(0.5 * np.sqrt(2.0) * gradient_noise_sd(noise_px, spacing_px, k))
