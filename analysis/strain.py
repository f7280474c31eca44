"""Strain of one step (frame pair) from its displacement field.

F = I + grad u with gradients from a k x k least-squares plane fit
(`gradients.plane_fit_gradients`), Green-Lagrange E = (F^T F - I)/2, and two
Hencky measures:

- areal (default): ``0.5 ln J`` with ``J = det F`` computed as
  ``0.5*log1p(J - 1)``, ``J - 1 = ux + vy + ux*vy - uy*vx`` (no cancellation for
  small strains); nodes with ``J <= j_min`` are invalid and counted;
- paper: ``0.5 ln(1 + Exx + Eyy)`` (the paper's Methods), kept to reproduce it.

Contraction is negative strain. Displacements are px per step on a grid in px,
so every strain is dimensionless.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value

from .gradients import plane_fit_gradients
from .vectorfield import VectorField


@dataclass(frozen=True)
class StrainField:
    """Strain of one step on the PIV grid (float64 arrays ``(ny, nx)``; NaN where undefined).

    Attributes
    ----------
    ux, uy, vx, vy : numpy.ndarray
        Displacement gradient components (du/dx, du/dy, dv/dx, dv/dy).
    exx, eyy, exy : numpy.ndarray
        Green-Lagrange strain components.
    jm1 : numpy.ndarray
        ``det F - 1`` (NaN where ``det F <= j_min``).
    hencky_areal : numpy.ndarray
        ``0.5 ln det F``.
    hencky_paper : numpy.ndarray
        ``0.5 ln(1 + Exx + Eyy)`` (NaN where the argument is <= 0).
    n_no_gradient : int
        Nodes where the plane fit had too few neighbours.
    n_invalid_j : int
        Nodes with a gradient but ``det F <= j_min``.
    n_invalid_paper : int
        Nodes with a gradient but ``1 + Exx + Eyy <= 0``.
    """

    ux: np.ndarray
    uy: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    exx: np.ndarray
    eyy: np.ndarray
    exy: np.ndarray
    jm1: np.ndarray
    hencky_areal: np.ndarray
    hencky_paper: np.ndarray
    n_no_gradient: int
    n_invalid_j: int
    n_invalid_paper: int

    @property
    def valid(self) -> np.ndarray:
        """Nodes with a finite areal Hencky strain."""
        return np.isfinite(self.hencky_areal)


def strain_from_gradients(
    ux: np.ndarray, uy: np.ndarray, vx: np.ndarray, vy: np.ndarray, *, j_min: float = 0.05
) -> StrainField:
    """Green-Lagrange and Hencky strains from displacement gradients.

    Parameters
    ----------
    ux, uy, vx, vy : numpy.ndarray
        du/dx, du/dy, dv/dx, dv/dy (same shape; NaN where unknown).
    j_min : float
        ``det F`` at or below this is invalid (0 < j_min < 1).

    Returns
    -------
    StrainField
    """
    if not 0 < j_min < 1:
        raise bad_value("j_min", j_min, "use a value in (0, 1), e.g. 0.05")
    ux, uy, vx, vy = (np.asarray(a, dtype=np.float64) for a in (ux, uy, vx, vy))
    exx = ux + 0.5 * (ux * ux + vx * vx)
    eyy = vy + 0.5 * (uy * uy + vy * vy)
    exy = 0.5 * (uy + vx + ux * uy + vx * vy)
    jm1 = ux + vy + ux * vy - uy * vx
    has_grad = np.isfinite(jm1)
    good_j = has_grad & (jm1 > j_min - 1.0)
    jm1 = np.where(good_j, jm1, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        h_areal = 0.5 * np.log1p(jm1)
        arg = exx + eyy
        good_p = has_grad & (arg > -1.0)
        h_paper = np.where(good_p, 0.5 * np.log1p(np.where(good_p, arg, 0.0)), np.nan)
    return StrainField(
        ux=ux, uy=uy, vx=vx, vy=vy, exx=exx, eyy=eyy, exy=exy, jm1=jm1,
        hencky_areal=h_areal, hencky_paper=h_paper,
        n_no_gradient=int((~has_grad).sum()),
        n_invalid_j=int((has_grad & ~good_j).sum()),
        n_invalid_paper=int((has_grad & ~good_p).sum()),
    )


def strain_field(field: VectorField, *, k: int = 3, j_min: float = 0.05, min_count: int | None = None) -> StrainField:
    """Strain of one step from its displacement field.

    Parameters
    ----------
    field : VectorField
        Displacements (px per step) on a regular grid; finite entries are used
        (replaced vectors included), NaN entries are ignored by the plane fit.
    k : int
        Odd side of the plane-fit neighbourhood.
    j_min : float
        ``det F`` at or below this is invalid and counted.
    min_count : int, optional
        Finite neighbours a fit needs (default ``(k//2+1)**2``).

    Returns
    -------
    StrainField
        All-NaN (with every node counted in ``n_no_gradient``) for a grid smaller than 2 x 2.
    """
    dy, dx = field.spacing_px
    if not (np.isfinite(dx) and np.isfinite(dy)):
        nan = np.full(field.shape, np.nan)
        return strain_from_gradients(nan, nan, nan, nan, j_min=j_min)
    gu, gv = plane_fit_gradients(field.u, field.v, dx=dx, dy=dy, k=k, min_count=min_count)
    return strain_from_gradients(gu.dfdx, gu.dfdy, gv.dfdx, gv.dfdy, j_min=j_min)


def nanmean_or_nan(a: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean of the finite entries (inside ``mask`` if given); NaN when there are none."""
    a = np.asarray(a)
    sel = np.isfinite(a) if mask is None else (np.isfinite(a) & mask)
    return float(a[sel].mean()) if sel.any() else float("nan")


def hencky_areal_mean(field: VectorField, *, k: int = 3, j_min: float = 0.05) -> float:
    """Spatial mean of the areal Hencky strain ``0.5 ln det F`` of one step.

    Parameters
    ----------
    field : VectorField
        Displacements of one frame pair.
    k : int
        Odd side of the plane-fit neighbourhood.
    j_min : float
        ``det F`` at or below this is left out.

    Returns
    -------
    float
        NaN when no node has a valid strain.
    """
    return nanmean_or_nan(strain_field(field, k=k, j_min=j_min).hencky_areal)


def hencky_paper_mean(field: VectorField, *, k: int = 3) -> float:
    """Spatial mean of the paper's ``0.5 ln(1 + Exx + Eyy)`` of one step (NaN when undefined everywhere)."""
    return nanmean_or_nan(strain_field(field, k=k).hencky_paper)
