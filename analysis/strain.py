"""Strain from displacement fields (first version: central differences)."""

from __future__ import annotations

import numpy as np

from .vectorfield import VectorField


def hencky_areal_mean(field: VectorField) -> float:
    """Spatial mean of the areal Hencky strain 0.5 ln det F of one step.

    Gradients by central differences on the grid (the full strain module
    replaces this with a least-squares plane fit).
    """
    dy, dx = field.spacing_px
    if not (np.isfinite(dx) and np.isfinite(dy)):
        return float("nan")
    uy, ux = np.gradient(field.u.astype(np.float64), dy, dx)
    vy, vx = np.gradient(field.v.astype(np.float64), dy, dx)
    jm1 = ux + vy + ux * vy - uy * vx
    with np.errstate(invalid="ignore"):
        h = 0.5 * np.log1p(np.where(jm1 > -0.95, jm1, np.nan))
    return float(np.nanmean(h)) if np.isfinite(h).any() else float("nan")
