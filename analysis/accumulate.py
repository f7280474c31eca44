"""Accumulating step strains over a run.

Two accumulations:

- the paper's: the spatial mean of each step's Hencky strain, summed frame by
  frame (`PaperAccumulator`). Sums quantities measured at fixed grid nodes, so
  on a moving, heterogeneous gel it mixes different material.
- Lagrangian (`LagrangianAccumulator`, the default for ``hencky_areal_cum``):
  material points start at the grid nodes of the first field and are advected
  by each measured displacement field; each step's ``0.5 ln J`` and ``F`` are
  interpolated at the points' current positions, summed and composed along the
  paths. The accumulated field lives on the reference (first) grid.

Interpolation is bilinear and NaN-aware: NaN corners are left out and the
weights renormalised; a point outside the grid hull gets NaN.
"""

from __future__ import annotations

import numpy as np

from gelstream.errors import InputError, bad_value

from .strain import StrainField, nanmean_or_nan
from .vectorfield import VectorField


def bilinear_nan(
    fields: list[np.ndarray], x: np.ndarray, y: np.ndarray, px: np.ndarray, py: np.ndarray
) -> list[np.ndarray]:
    """Sample gridded fields at points by NaN-aware bilinear interpolation.

    Parameters
    ----------
    fields : list of numpy.ndarray
        Arrays ``(ny, nx)`` on the regular grid ``x`` (columns), ``y`` (rows).
    x, y : numpy.ndarray
        1-D grid coordinates (regular, increasing, at least 2 each).
    px, py : numpy.ndarray
        Point coordinates (same shape).

    Returns
    -------
    list of numpy.ndarray
        Values at the points; NaN outside the grid hull or where all four corners are NaN.
    """
    x0, dx = float(x[0]), float(x[1] - x[0])
    y0, dy = float(y[0]), float(y[1] - y[0])
    nx, ny = len(x), len(y)
    fx = (px - x0) / dx
    fy = (py - y0) / dy
    inside = (fx >= 0) & (fx <= nx - 1) & (fy >= 0) & (fy <= ny - 1)
    fx = np.where(inside, fx, 0.0)
    fy = np.where(inside, fy, 0.0)
    i0 = np.minimum(np.floor(fx).astype(np.intp), nx - 2)
    j0 = np.minimum(np.floor(fy).astype(np.intp), ny - 2)
    tx = fx - i0
    ty = fy - j0
    corners = ((j0, i0, (1 - tx) * (1 - ty)), (j0, i0 + 1, tx * (1 - ty)),
               (j0 + 1, i0, (1 - tx) * ty), (j0 + 1, i0 + 1, tx * ty))
    stack = np.stack([np.asarray(f, dtype=np.float64) for f in fields]).reshape(len(fields), -1)
    fin = np.isfinite(stack)
    vals0 = np.where(fin, stack, 0.0)
    wfin = fin.astype(np.float64)
    num = np.zeros((len(fields), *px.shape))
    den = np.zeros_like(num)
    for jj, ii, w in corners:
        flat = jj * nx + ii  # one flat gather per corner for all fields
        wf = np.take(wfin, flat, axis=1) * w
        num += np.take(vals0, flat, axis=1) * wf
        den += wf
    with np.errstate(invalid="ignore", divide="ignore"):
        res = num / den
    res[:, ~inside] = np.nan
    res[den <= 1e-12] = np.nan
    return list(res)


class PaperAccumulator:
    """The paper's cumulative strain: the per-step spatial means summed frame by frame.

    A step whose mean is NaN adds nothing (and is counted in ``n_missing``).
    """

    def __init__(self) -> None:
        self.total = 0.0
        self.n_missing = 0

    def add(self, step_mean: float) -> float:
        """Add one step's mean; return the running sum."""
        if np.isfinite(step_mean):
            self.total += float(step_mean)
        else:
            self.n_missing += 1
        return self.total


class LagrangianAccumulator:
    """Areal Hencky strain and deformation gradient accumulated along material paths.

    Material points start at the nodes of the first field's grid. Each `add`
    interpolates the step's displacement, ``J - 1`` and gradients at the points'
    current positions, adds ``0.5 ln J`` to each point, composes
    ``F_total <- F_step(x_p) F_total`` (unless ``compose_f=False``, which saves
    four of the seven interpolations) and moves the points by the displacement.

    Steps on a grid smaller than 2 x 2 before the first usable one are skipped
    (counted in ``n_skipped``). A point whose displacement cannot be
    interpolated (NaN or outside the grid) is lost; a point whose step strain is NaN stops having a complete
    accumulated value (its field entry becomes NaN) but keeps moving. The scalar
    `mean_cum` is the sum over steps of the mean step strain over the points
    that had one, which stays defined when some points miss a step.
    """

    def __init__(self, *, compose_f: bool = True) -> None:
        self.compose_f = bool(compose_f)
        self.n_steps = 0
        self.n_skipped = 0
        self.mean_cum = 0.0
        self.last_step = np.zeros((0, 0))
        """The latest step's ``0.5 ln J`` per material point (reference grid; NaN where undefined)."""
        self._x: np.ndarray | None = None
        self._y: np.ndarray | None = None

    def _start(self, field: VectorField) -> None:
        self._x = np.asarray(field.x, dtype=np.float64)
        self._y = np.asarray(field.y, dtype=np.float64)
        gx, gy = np.meshgrid(self._x, self._y)
        self.px, self.py = gx.copy(), gy.copy()
        shape = gx.shape
        self.alive = np.ones(shape, bool)
        self.complete = np.ones(shape, bool)
        self.cum = np.zeros(shape)
        self.last_step = np.full(shape, np.nan)
        self.F = np.zeros((4, *shape))
        self.F[0] = 1.0
        self.F[3] = 1.0

    @property
    def shape(self) -> tuple[int, int] | None:
        """Grid shape of the reference configuration (None before the first step)."""
        return None if self._x is None else (len(self._y), len(self._x))

    def add(self, field: VectorField, strain: StrainField, *, point_mask: np.ndarray | None = None) -> float:
        """Accumulate one step; return the running mean accumulated areal Hencky strain.

        Parameters
        ----------
        field : VectorField
            The step's displacements (same grid every step).
        strain : StrainField
            Its strain (`strain.strain_field`).
        point_mask : numpy.ndarray of bool, optional
            Material points (reference-grid shape) that count in the step's mean (e.g. inside the gel).

        Raises
        ------
        InputError
            If the field's grid differs from the first field's grid.
        """
        if self._x is None:
            if min(field.shape) < 2:  # no gradients on such a grid: nothing to accumulate (counted)
                self.n_skipped += 1
                return self.mean_cum
            self._start(field)
        elif field.shape != self.shape or not (
            np.allclose(field.x, self._x) and np.allclose(field.y, self._y)
        ):
            raise InputError(
                f"vector field grid {field.shape} differs from the run's first grid {self.shape}: "
                "keep one PIV grid per run (same window, step and ROI)"
            )
        px, py = self.px[self.alive], self.py[self.alive]
        grads = [strain.ux, strain.uy, strain.vx, strain.vy] if self.compose_f else []
        u, v, jm1, *g = bilinear_nan([field.u, field.v, strain.jm1, *grads], self._x, self._y, px, py)
        with np.errstate(invalid="ignore"):
            h = 0.5 * np.log1p(jm1)
        step = np.full(self.cum.shape, np.nan)
        step[self.alive] = h
        self.last_step = step
        hm = h if point_mask is None else np.where(point_mask[self.alive], h, np.nan)
        self.mean_cum += nanmean_or_nan(hm) if np.isfinite(hm).any() else 0.0
        hfin = np.isfinite(step)
        self.cum = np.where(hfin, self.cum + np.where(hfin, step, 0.0), self.cum)
        self.complete &= hfin
        if self.compose_f:  # F_total <- F_step(x_p) F_total
            ux, uy, vx, vy = g
            fs = np.full((4, *self.cum.shape), np.nan)
            fs[0][self.alive] = 1 + ux
            fs[1][self.alive] = uy
            fs[2][self.alive] = vx
            fs[3][self.alive] = 1 + vy
            a, b, c, d = self.F
            self.F = np.stack([fs[0] * a + fs[1] * c, fs[0] * b + fs[1] * d,
                               fs[2] * a + fs[3] * c, fs[2] * b + fs[3] * d])
        moved = np.isfinite(u) & np.isfinite(v)
        idx = np.flatnonzero(self.alive.ravel())
        self.px.ravel()[idx[moved]] += u[moved]
        self.py.ravel()[idx[moved]] += v[moved]
        lost = np.zeros(self.alive.size, bool)
        lost[idx[~moved]] = True
        self.alive &= ~lost.reshape(self.alive.shape)
        self.n_steps += 1
        return self.mean_cum

    @property
    def cum_field(self) -> np.ndarray:
        """Accumulated ``0.5 ln J`` per material point on the reference grid (NaN if lost or incomplete)."""
        if self._x is None:
            return np.zeros((0, 0))
        return np.where(self.alive & self.complete, self.cum, np.nan)

    @property
    def n_lost(self) -> int:
        """Material points lost (left the grid or hit an undefined displacement)."""
        return 0 if self._x is None else int((~self.alive).sum())

    def green_lagrange(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Accumulated Green-Lagrange ``(Exx, Eyy, Exy)`` from the composed F, on the reference grid.

        Raises
        ------
        ConfigError
            If the accumulator was made with ``compose_f=False``.
        """
        if not self.compose_f:
            raise bad_value("compose_f", False, "make the accumulator with compose_f=True to have the composed F")
        a, b, c, d = self.F
        exx = 0.5 * (a * a + c * c - 1)
        eyy = 0.5 * (b * b + d * d - 1)
        exy = 0.5 * (a * b + c * d)
        return exx, eyy, exy


def fixed_grid_cumulative(strains: list[StrainField]) -> np.ndarray:
    """Per-node sum of step ``0.5 ln J`` at fixed grid nodes (the naive accumulation, for comparison)."""
    return np.sum([s.hencky_areal for s in strains], axis=0)
