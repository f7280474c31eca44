"""Did the PIV follow the pair? The gel's outline against the displacement field.

Two frames' segmentations say how far the gel's outline moved, independently of
the PIV; the PIV field, applied to the earlier outline, says where it should have
gone. A pair whose outline moved beyond what the PIV windows follow (a quarter of
the first window, the multipass's range without a predictor) while the field
explains less than half of that motion was not followed: its strain step is not
measured, and every accumulated strain misses it (a depinning that snaps the gel
tens of px in one frame interval; docs/sim.md, avalanche kinematics). Both
numbers are the 95th percentile over the outline, in frame px:

- ``moved_px``: the symmetric outline-to-outline distance of the two masks;
- ``unexplained_px``: the distance from each earlier outline point moved by the
  field (bilinear between the nodes, the nearest finite node outside them) to the
  later outline.

The frame's edge is not the gel's outline (a gel across the frame keeps it out). The
outline is that of every piece of the gel (`Segmentation.pieces`): a gel that tears in
two has moved apart, not lost a piece. A hole or a crack opening inside moves the
later outline away from the earlier one (``moved_px``) but leaves the field-moved
earlier outline on the later one: it is no unfollowed motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .segmentation import Segmentation
from .vectorfield import VectorField

RANGE_FRACTION = 0.25
"""The displacement a window follows without a predictor, as a fraction of its side (the quarter-window rule)."""
UNEXPLAINED_FRACTION = 0.5
"""A pair is unfollowed when the field leaves more than this fraction of the outline's motion unexplained."""
PERCENTILE = 95.0


@dataclass(frozen=True)
class OutlineMotion:
    """How far the outline moved between two frames and how much of it a displacement field leaves unexplained.

    Attributes
    ----------
    moved_px : float
        95th percentile of the symmetric outline-to-outline distance, frame px (NaN without an outline).
    unexplained_px : float
        95th percentile of the distance from the field-moved earlier outline to the later one, frame px.
    n_points : int
        Outline points of the earlier mask used (working grid).
    """

    moved_px: float
    unexplained_px: float
    n_points: int

    def unfollowed(self, range_px: float) -> bool:
        """True when the outline moved beyond ``range_px`` and the field explains less than half of it."""
        return bool(np.isfinite(self.moved_px) and np.isfinite(self.unexplained_px)
                    and self.moved_px > range_px and self.unexplained_px > UNEXPLAINED_FRACTION * self.moved_px)


NOT_MEASURED = OutlineMotion(float("nan"), float("nan"), 0)


def _outline(mask: np.ndarray) -> np.ndarray:
    """The mask's boundary pixels; outside the frame counts as gel, so the frame's edge is no outline."""
    m = mask.astype(np.uint8)
    eroded = cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=1)
    return mask & ~eroded.astype(bool)


def _material(seg: Segmentation) -> np.ndarray:
    """Every piece of the gel (a gel torn in two is still both pieces, not its largest one)."""
    return np.asarray(seg.pieces if seg.pieces is not None else seg.mask, bool)


def _points(outline: np.ndarray, k: float) -> np.ndarray:
    """The outline pixels' centres in frame px, ``(n, 2)`` as (x, y)."""
    rows, cols = np.nonzero(outline)
    return np.column_stack([(cols + 0.5) * k - 0.5, (rows + 0.5) * k - 0.5])


def _filled(values: np.ndarray) -> np.ndarray:
    """``values`` with every non-finite node replaced by its nearest finite node's value."""
    bad = ~np.isfinite(values)
    if not bad.any():
        return values
    idx = ndimage.distance_transform_edt(bad, return_distances=False, return_indices=True)
    return values[tuple(idx)]


def range_px(field: VectorField, window_px: float) -> float:
    """What the field's PIV follows without a predictor: ``RANGE_FRACTION`` of its first (largest) window.

    A field whose settings do not list the passes (a replay of stored fields) uses twice ``window_px``, the
    last pass's window (every preset's first pass is twice its last).
    """
    windows = field.settings.get("windows") if field.settings else None
    try:
        first = max(float(w) for w in windows) if windows else 2.0 * float(window_px)
    except (TypeError, ValueError):
        first = 2.0 * float(window_px)
    return RANGE_FRACTION * first


def outline_motion(ref: Segmentation, cur: Segmentation, field: VectorField) -> OutlineMotion:
    """The outline's motion from ``ref`` (earlier frame) to ``cur`` and what ``field`` leaves of it unexplained.

    Parameters
    ----------
    ref, cur : Segmentation
        The earlier and the later frame's gel, on the same working grid (their ``pieces``).
    field : VectorField
        Displacements from the earlier frame to the later one, frame px.

    Returns
    -------
    OutlineMotion
        `NOT_MEASURED` (NaN) when either mask has no outline inside the frame, the grids differ or the
        field is empty; a field without a finite node explains nothing (read as zero displacement).
    """
    a, b = _material(ref), _material(cur)
    fu, fv = np.asarray(field.u, np.float64), np.asarray(field.v, np.float64)
    finite = np.isfinite(fu) & np.isfinite(fv)
    if a.shape != b.shape or ref.factor != cur.factor or fu.size == 0:
        return NOT_MEASURED
    oa, ob = _outline(a), _outline(b)
    if not oa.any() or not ob.any():
        return NOT_MEASURED
    k = float(ref.factor)
    pa, pb = _points(oa, k), _points(ob, k)
    ta, tb = cKDTree(pa), cKDTree(pb)
    moved = float(np.percentile(np.concatenate([tb.query(pa)[0], ta.query(pb)[0]]), PERCENTILE))
    px, py = pa[:, 0], pa[:, 1]
    x, y = np.asarray(field.x, np.float64), np.asarray(field.y, np.float64)
    # the field's node index of every outline point (a single row or column: its only node)
    ci = (px - x[0]) / (x[1] - x[0]) if x.size > 1 else np.zeros_like(px)
    ri = (py - y[0]) / (y[1] - y[0]) if y.size > 1 else np.zeros_like(py)
    if finite.any():
        u, v = _filled(np.where(finite, fu, np.nan)), _filled(np.where(finite, fv, np.nan))
    else:  # the PIV found nothing anywhere: it explains none of the motion
        u, v = np.zeros(fu.shape), np.zeros(fv.shape)
    du = ndimage.map_coordinates(u, [ri, ci], order=1, mode="nearest")
    dv = ndimage.map_coordinates(v, [ri, ci], order=1, mode="nearest")
    unexplained = float(np.percentile(tb.query(np.column_stack([px + du, py + dv]))[0], PERCENTILE))
    return OutlineMotion(moved, unexplained, len(pa))
