"""Ground truth of the lattice at the scale the pipeline measures: PIV windows and the gel's outline.

The network's nodes define a piecewise-linear map from their reference
positions (the first frame) to their current ones (linear on each Delaunay
triangle of the reference nodes). Two measures of it:

- `window_hencky`: for each PIV window (a square of side ``window`` centred on
  a grid point, in the reference frame), the deformation gradient averaged
  over the window, F_w = (1/A) integral of grad(phi) dA = (1/A) closed integral
  of phi n ds (Green), and 0.5 ln det F_w. PIV measures the displacement of a
  window's texture, not of its single triangles, so this is what a
  window-scale measurement should reproduce; the area-weighted mean of
  0.5 ln J over the triangles (`render.mean_areal_hencky`) is a mean of logs
  of small elements and is more negative wherever the contraction is
  heterogeneous (Jensen).
- `material_area`: the current area of the material region, the union of the
  reference Delaunay triangles whose edges are all shorter than
  ``max_edge`` (the holes of the diluted lattice inside it count, the
  concave bays of its outline do not), 0.5 ln(A / A_0).
- `outline_area`: the area inside the gel's outline as an observer sees it:
  the material triangles that are not torn open (areal stretch
  J = A / A_ref below ``j_tear``), rasterised, holes filled. When a gel peels
  off a wall, the nodes that never let go stay there, joined to the gel by a
  few stretched filaments; `material_area` counts the triangles spanning that
  gap (on a 32 x 32 pinned-long run, 0.5 ln(A/A0) = -0.15 against -0.29
  inside the outline), a segmentation does not. This is the truth of the
  boundary strain (docs/sim.md); it depends little on ``j_tear``
  (-0.298, -0.291, -0.287 for 1.5, 2, 3).
- `wall_gap_px`: how far the gel's edge has left its walls, the larger over
  the two walls of the median distance across the wall (|x - x_pinned|) of
  the nodes pinned there at the start. The visible depinning frame
  (``detach_frame_edge``) is the first at which it reaches `EDGE_DETACH_PX`;
  `outline_wall_gaps_px` measures the same on the outline's rows (how a
  segmentation's median row sees it; ``detach_frame_outline``: its growth
  since the first frame reaches `EDGE_DETACH_PX`);
  ``detach_frame`` (half of one wall's nodes released, `sim.walls.detach_time`)
  counts force-threshold releases, which move the edge 0.1-0.7 px each and
  then stop (docs/detection.md "Lattice runs").
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay

from gelstream.errors import bad_value


class ReferenceMap:
    """The piecewise-linear map from reference to current node positions (pixels).

    Parameters
    ----------
    ref_px : ndarray (n, 2)
        Reference positions (x = column, y = row), px.
    max_edge_px : float
        Triangles with a longer edge are outside the material (`material_area`).
    """

    def __init__(self, ref_px: np.ndarray, *, max_edge_px: float) -> None:
        ref = np.asarray(ref_px, dtype=np.float64)
        if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] < 3:
            raise bad_value("ref_px", getattr(ref, "shape", None), "give (n >= 3, 2) node positions")
        self.ref = ref
        self.tri = Delaunay(ref)
        s = self.tri.simplices
        edges = np.stack([ref[s[:, 1]] - ref[s[:, 0]], ref[s[:, 2]] - ref[s[:, 1]], ref[s[:, 0]] - ref[s[:, 2]]], 1)
        self.material = np.all(np.hypot(edges[..., 0], edges[..., 1]) < max_edge_px, axis=1)
        self.area0 = float(np.sum(np.abs(_areas(ref, s[self.material]))))
        self._area_ref: np.ndarray | None = None

    def apply(self, cur_px: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Current positions of reference points ``pts`` (..., 2); NaN outside the reference hull."""
        cur = np.asarray(cur_px, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        simp = self.tri.find_simplex(flat)
        ok = simp >= 0
        out = np.full(flat.shape, np.nan)
        t = self.tri.transform[simp[ok]]
        bary2 = np.einsum("nij,nj->ni", t[:, :2], flat[ok] - t[:, 2])
        bary = np.column_stack([bary2, 1.0 - bary2.sum(1)])
        verts = self.tri.simplices[simp[ok]]
        out[ok] = np.einsum("ni,nij->nj", bary, cur[verts])
        return out.reshape(pts.shape)

    def material_area(self, cur_px: np.ndarray) -> float:
        """Current area (px^2) of the reference material triangles."""
        return float(np.sum(np.abs(_areas(np.asarray(cur_px, np.float64), self.tri.simplices[self.material]))))

    def outline_area(
        self, cur_px: np.ndarray, shape: tuple[int, int], *, j_tear: float = 3.0, upsample: int = 4
    ) -> float:
        """Area (px^2) inside the outline of the untorn material, holes filled.

        Parameters
        ----------
        cur_px : ndarray (n, 2)
            Current node positions, px.
        shape : (rows, cols)
            Frame shape; the material is rasterised on it, ``upsample`` times finer.
        j_tear : float
            A material triangle stretched to ``j_tear`` times its reference area or more is torn
            open and left out (unless it ends up inside the outline: holes are filled).
        upsample : int
            Raster refinement (the area is quantised to ``1 / upsample**2`` px^2).
        """
        up = int(upsample)
        return float(self.outline_raster(cur_px, shape, j_tear=j_tear, upsample=up).sum()) / up**2

    def outline_raster(
        self, cur_px: np.ndarray, shape: tuple[int, int], *, j_tear: float = 3.0, upsample: int = 4
    ) -> np.ndarray:
        """Bool raster (``upsample`` times the frame's grid) of the untorn material, holes filled (`outline_area`)."""
        import cv2
        from scipy import ndimage

        if not j_tear > 1:
            raise bad_value("j_tear", j_tear, "give an areal stretch > 1 (3: a third of the dye density)")
        cur = np.asarray(cur_px, np.float64)
        tri = self.tri.simplices[self.material]
        if self._area_ref is None:
            self._area_ref = np.abs(_areas(self.ref, tri))
        keep = np.abs(_areas(cur, tri)) < j_tear * self._area_ref
        up = int(upsample)
        img = np.zeros((int(shape[0]) * up, int(shape[1]) * up), np.uint8)
        pts = np.round(cur[tri[keep]] * up).astype(np.int32)
        if len(pts):
            cv2.fillPoly(img, list(pts), 1)
        return ndimage.binary_fill_holes(img)


def outline_wall_gaps_px(raster: np.ndarray, walls_px: tuple[float, float], *,
                         upsample: int = 4) -> tuple[float, float]:
    """Median distance over the outline's rows from each wall to the outline (px), as the masks measure it.

    ``raster``: `ReferenceMap.outline_raster`; the left edge of a row is its first material pixel, the right
    its last (`analysis.pathways.edge_gaps` on a segmentation). NaN without material.
    """
    m = np.asarray(raster, bool)
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return float("nan"), float("nan")
    sub = m[rows]
    first = np.argmax(sub, axis=1) / upsample
    last = (sub.shape[1] - np.argmax(sub[:, ::-1], axis=1)) / upsample
    return float(np.median(first)) - walls_px[0], walls_px[1] - float(np.median(last))


def _areas(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    u = p[tri[:, 1]] - p[tri[:, 0]]
    v = p[tri[:, 2]] - p[tri[:, 0]]
    return 0.5 * (u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])


def window_hencky(
    rmap: ReferenceMap, cur_px: np.ndarray, x: np.ndarray, y: np.ndarray, window: float, *, per_side: int = 16
) -> np.ndarray:
    """0.5 ln det of the window-averaged deformation gradient at each grid point.

    Parameters
    ----------
    rmap : ReferenceMap
    cur_px : ndarray (n, 2)
        Current node positions, px.
    x, y : 1-D arrays
        Window centres (reference frame), px.
    window : float
        Window side, px.
    per_side : int
        Midpoint samples of phi on each side of the window (the map is
        piecewise linear, so the boundary integral converges quickly).

    Returns
    -------
    ndarray (len(y), len(x))
        NaN where part of a window's outline lies outside the reference hull or det <= 0.
    """
    if not window > 0:
        raise bad_value("window", window, "give a window side > 0 px")
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    h = window / 2.0
    u = (np.arange(per_side) + 0.5) / per_side * window - h  # midpoints along a side
    ds = window / per_side
    # counter-clockwise in (x, y): bottom (y = -h, n = -y), right (+x), top (+y), left (-x)
    sides = [
        (np.column_stack([u, np.full_like(u, -h)]), (0.0, -1.0)),
        (np.column_stack([np.full_like(u, h), u]), (1.0, 0.0)),
        (np.column_stack([u, np.full_like(u, h)]), (0.0, 1.0)),
        (np.column_stack([np.full_like(u, -h), u]), (-1.0, 0.0)),
    ]
    offs = np.concatenate([s for s, _ in sides])  # (4 per_side, 2)
    normals = np.repeat(np.array([n for _, n in sides]), per_side, axis=0)
    cy, cx = np.meshgrid(y, x, indexing="ij")
    centres = np.stack([cx, cy], -1)  # (ny, nx, 2)
    pts = centres[:, :, None, :] + offs[None, None]  # (ny, nx, m, 2)
    phi = rmap.apply(cur_px, pts)
    area = window * window
    # F_ab = (1/A) sum phi_a n_b ds
    f = np.einsum("yxma,mb->yxab", phi, normals) * ds / area
    det = f[..., 0, 0] * f[..., 1, 1] - f[..., 0, 1] * f[..., 1, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = 0.5 * np.log(np.where(det > 0, det, np.nan))
    return out


EDGE_DETACH_PX = 6.0
"""The gel has visibly left a wall when that wall's median node is this far off it (px; the masks' wall tolerance)."""


def wall_gap_px(ref_px: np.ndarray, cur_px: np.ndarray, walls: list[np.ndarray]) -> float:
    """How far the gel's edge is off its walls: max over the walls of the median ``|x - x_ref|`` of its nodes, px.

    Parameters
    ----------
    ref_px, cur_px : ndarray (n, 2)
        Reference (pinned) and current positions of every node (x = column), px.
    walls : list of int ndarrays
        The node indices of each wall (the nodes pinned at the start).

    Returns
    -------
    float
        0.0 without walls (a free gel).
    """
    ref = np.asarray(ref_px, np.float64)
    cur = np.asarray(cur_px, np.float64)
    gaps = [float(np.median(np.abs(cur[w, 0] - ref[w, 0]))) for w in walls if len(w)]
    return max(gaps, default=0.0)
