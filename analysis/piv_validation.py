"""Validation of PIV vectors and replacement of the rejected ones.

- Normalised median test (Westerweel & Scarano 2005): a vector is an outlier
  when ``|u - med| / (med(|u_i - med|) + eps) > threshold`` for u or v, over
  its valid 8-neighbours.
- Peak ratio (first / second correlation peak) and correlation coefficient
  thresholds (the latter catches wrapped displacements above half a window,
  which are consistent with their neighbours and would pass a median test).
- Replacement: rejected vectors inside the mask get the mean of their known
  neighbours, sweep after sweep (`kernels.piv_fill_invalid`); they are finite
  but keep ``valid = False``.
"""

from __future__ import annotations

import numpy as np

from .kernels import piv_fill_invalid, piv_neighbour_median


def normalized_median_outliers(
    u: np.ndarray, v: np.ndarray, valid: np.ndarray, *, threshold: float = 2.0, eps_px: float = 0.1
) -> np.ndarray:
    """Vectors that fail the normalised median test against their valid neighbours.

    Parameters
    ----------
    u, v : numpy.ndarray
        2-D displacement, px.
    valid : numpy.ndarray
        Bool: only these vectors are tested and used as neighbours.
    threshold : float
        Normalised residual above which a vector is an outlier (2 is the usual choice).
    eps_px : float
        Noise level added to the residual median, px (0.1 for sub-pixel PIV).

    Returns
    -------
    numpy.ndarray
        Bool, True for outliers (and for valid vectors with no valid neighbour on a grid
        larger than one vector, which cannot be confirmed).
    """
    out = np.zeros(u.shape, bool)
    for f in (u, v):
        g = np.where(valid, f, np.nan)
        med, res, count = piv_neighbour_median(g)
        with np.errstate(invalid="ignore"):
            r = np.abs(g - med) / (res + eps_px)
        out |= valid & (count > 0) & (r > threshold)
    if u.size > 1:
        _, _, count = piv_neighbour_median(np.where(valid, np.float32(0), np.float32(np.nan)))
        out |= valid & (count == 0)
    return out


def replace_invalid(
    u: np.ndarray, v: np.ndarray, valid: np.ndarray, fillable: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Replace invalid vectors inside ``fillable`` by the mean of their known neighbours.

    Parameters
    ----------
    u, v : numpy.ndarray
        2-D displacement, px.
    valid : numpy.ndarray
        Bool, True where the vector is kept.
    fillable : numpy.ndarray
        Bool, True where a rejected vector may be replaced.

    Returns
    -------
    tuple of numpy.ndarray
        float32 ``(u, v)``; NaN where nothing could be filled (no valid vector reachable).
    """
    known = valid & np.isfinite(u) & np.isfinite(v)
    if not known.any():
        nan = np.full(u.shape, np.nan, np.float32)
        return nan, nan.copy()
    return piv_fill_invalid(u, v, known, fillable)
