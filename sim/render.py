"""Fluorescence-like frames of the network, and the true displacement field on a grid.

The camera model, in photo-electrons: each filament is a line of dye with a
per-filament brightness (log-normal, so the texture is not periodic) plus
bright puncta (dye clusters at fixed fractions along edges, material points
that move with the network); lines and puncta are splatted bilinearly,
blurred by a Gaussian PSF, put on a uniform background, then shot noise
(Gaussian with variance = signal, the Poisson limit above a few tens of
electrons) and read noise are added, and the result is offset and quantised to
uint16. Pixels outside [0, 65535] are clipped and counted
(`Renderer.last_saturated`), never silently.

Dense dye (optional, ``CameraParams.dye_per_px2 > 0`` and `Renderer.fill_dye`):
the lattice is a coarse-grained gel, a few filaments per PIV window, while a
real gel's dye fills the material far below its spacing. Dye points are placed
uniformly in given triangles of nodes (the truth's material triangles,
`sim.truth.ReferenceMap`) by barycentric coordinates drawn once, so they move
with the network's piecewise-affine map, the very map the window truth
averages: the frames become a textured continuum that carries the truth's
deformation, with the filaments and puncta drawn on top. Conserved dye: a
triangle that contracts gets brighter.

Geometry: px = origin + scale * (x, y) in lattice units; +x along columns,
+y along rows (no flip). The scale is fixed from the initial network so that
it fills ``1 - 2 margin`` of the frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gelstream.errors import bad_value
from gelstream.sim import kernels
from gelstream.sim.network import Network


@dataclass(frozen=True)
class CameraParams:
    """Camera and dye constants (electrons, px).

    ``dye_per_px2``: dense dye points per px^2 of the initial material (0: filaments and puncta only, the
    default); ``dye_e``: electrons of a dye point (log-normal spread ``dye_sigma``).
    """

    psf_sigma_px: float = 1.2
    line_e_per_px: float = 60.0
    punctum_e: float = 1500.0
    puncta_per_edge: float = 1.5
    background_e: float = 100.0
    read_noise_e: float = 3.0
    offset_adu: float = 100.0
    gain_adu_per_e: float = 1.0
    brightness_sigma: float = 0.4
    margin: float = 0.08
    dye_per_px2: float = 0.0
    dye_e: float = 400.0
    dye_sigma: float = 0.5


class Renderer:
    """Render positions of one network to uint16 frames of a fixed shape.

    Parameters
    ----------
    net : Network
        Topology and the initial positions that fix the view.
    shape : (rows, cols)
    camera : CameraParams
    seed : int
        Seed of dye brightness, puncta and camera noise.
    """

    def __init__(
        self,
        net: Network,
        *,
        shape: tuple[int, int] = (512, 512),
        camera: CameraParams | None = None,
        seed: int | None = 0,
    ) -> None:
        h, w = (int(shape[0]), int(shape[1]))
        if h < 8 or w < 8:
            raise bad_value("shape", shape, "give at least 8 x 8 px")
        self.shape = (h, w)
        self.camera = cam = camera or CameraParams()
        self.edges = np.ascontiguousarray(net.edges)
        rng = np.random.default_rng(seed)
        self._noise_rng = np.random.default_rng(rng.integers(2**63))
        p = net.positions
        lo, hi = p.min(0), p.max(0)
        span = np.maximum(hi - lo, 1e-9)
        self.scale = float(min((w * (1 - 2 * cam.margin)) / span[0], (h * (1 - 2 * cam.margin)) / span[1]))
        centre = np.array([w / 2.0, h / 2.0])
        self.origin = centre - self.scale * (lo + hi) / 2.0
        n_fil = int(net.edge_filament.max()) + 1 if net.n_edges else 0
        fil_b = rng.lognormal(0.0, cam.brightness_sigma, size=n_fil)
        self.edge_weight = np.ascontiguousarray(fil_b[net.edge_filament] * cam.line_e_per_px, dtype=np.float64)
        n_p = rng.poisson(cam.puncta_per_edge * net.n_edges)
        self.punctum_edge = rng.integers(0, max(net.n_edges, 1), size=n_p)
        self.punctum_u = rng.random(n_p)
        self.punctum_weight = cam.punctum_e * rng.lognormal(0.0, 0.5, size=n_p)
        self.last_saturated = 0
        # its own stream: the filaments, puncta and noise above do not change with the dye
        self._dye_rng = np.random.default_rng(None if seed is None else [int(seed), 0xD7E])
        self.dye_tri = np.zeros((0, 3), np.int64)
        self.dye_bary = np.zeros((0, 3))
        self.dye_weight = np.zeros(0)

    def fill_dye(self, triangles: np.ndarray, reference: np.ndarray) -> int:
        """Fill ``triangles`` with dye points at ``camera.dye_per_px2`` of their area in ``reference``.

        Parameters
        ----------
        triangles : ndarray (m, 3) int
            Node indices (into the positions given to `render`) of the triangles the dye fills.
        reference : ndarray (n_nodes, 2)
            Positions (lattice units) at which the dye is laid down (uniform density there).

        Returns
        -------
        int
            Number of dye points (each keeps its triangle and barycentric coordinates).
        """
        tri = np.asarray(triangles, np.int64)
        if tri.ndim != 2 or tri.shape[1] != 3:
            raise bad_value("triangles", getattr(tri, "shape", None), "give (m, 3) node indices")
        density = float(self.camera.dye_per_px2)
        if not density > 0:
            raise bad_value("camera.dye_per_px2", density, "give a dye density > 0 points per px^2 to fill dye")
        p = self.to_px(np.asarray(reference, np.float64))
        u, v = p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]
        area = 0.5 * np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
        rng = self._dye_rng
        n = rng.poisson(density * area)
        which = np.repeat(np.arange(tri.shape[0]), n)
        r = np.sqrt(rng.random(which.size))
        s = rng.random(which.size)
        self.dye_tri = tri[which]
        self.dye_bary = np.column_stack([1.0 - r, r * (1.0 - s), r * s])
        self.dye_weight = self.camera.dye_e * rng.lognormal(0.0, self.camera.dye_sigma, size=which.size)
        return int(which.size)

    def dye_px(self, x: np.ndarray) -> np.ndarray:
        """Pixel positions (x = column, y = row) of the dye points for node positions x."""
        px = self.to_px(x)
        return np.einsum("pi,pij->pj", self.dye_bary, px[self.dye_tri])

    def to_px(self, x: np.ndarray) -> np.ndarray:
        """Positions (lattice units) to pixel coordinates (x = column, y = row)."""
        return self.origin + self.scale * np.asarray(x)

    def expected_electrons(self, x: np.ndarray) -> np.ndarray:
        """Noise-free image in electrons (float32), PSF and background included."""
        h, w = self.shape
        px = self.to_px(x)
        img = np.zeros((h, w), dtype=np.float64)
        p0 = np.ascontiguousarray(px[self.edges[:, 0]])
        p1 = np.ascontiguousarray(px[self.edges[:, 1]])
        kernels.splat_segments(p0, p1, self.edge_weight, img, 0.7)
        if self.punctum_u.size:
            e = self.punctum_edge
            pts = p0[e] + self.punctum_u[:, None] * (p1[e] - p0[e])
            kernels.splat_points(np.ascontiguousarray(pts), self.punctum_weight, img)
        if self.dye_weight.size:
            kernels.splat_points(np.ascontiguousarray(self.dye_px(x)), self.dye_weight, img)
        img = img.astype(np.float32)
        s = self.camera.psf_sigma_px
        if s > 0:
            img = cv2.GaussianBlur(img, (0, 0), sigmaX=s, sigmaY=s, borderType=cv2.BORDER_CONSTANT)
        img += np.float32(self.camera.background_e)
        return img

    def render(self, x: np.ndarray) -> np.ndarray:
        """One noisy uint16 frame of positions x."""
        cam = self.camera
        lam = self.expected_electrons(x)
        noise = self._noise_rng.standard_normal(lam.shape, dtype=np.float32)
        sd = np.sqrt(np.maximum(lam, 0) + np.float32(cam.read_noise_e**2))
        adu = (lam + sd * noise) * np.float32(cam.gain_adu_per_e) + np.float32(cam.offset_adu)
        over = adu > 65535
        under = adu < 0
        self.last_saturated = int(np.count_nonzero(over) + np.count_nonzero(under))
        np.clip(adu, 0, 65535, out=adu)
        return np.rint(adu).astype(np.uint16)


def splat_segments_reference(p0: np.ndarray, p1: np.ndarray, weight: np.ndarray, shape, step_px: float) -> np.ndarray:
    """Numpy reference of `kernels.splat_segments`."""
    img = np.zeros(shape)
    for s in range(p0.shape[0]):
        d = p1[s] - p0[s]
        length = float(np.hypot(*d))
        ns = int(length / step_px) + 1
        u = (np.arange(ns) + 0.5) / ns
        pts = p0[s] + u[:, None] * d
        _bilinear_add(img, pts, np.full(ns, weight[s] * length / ns))
    return img


def _bilinear_add(img: np.ndarray, pts: np.ndarray, q: np.ndarray) -> None:
    h, w = img.shape
    ix = np.floor(pts[:, 0]).astype(int)
    iy = np.floor(pts[:, 1]).astype(int)
    fx = pts[:, 0] - ix
    fy = pts[:, 1] - iy
    for dx, dy, wt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        cx, cy = ix + dx, iy + dy
        ok = (cx >= 0) & (cy >= 0) & (cx < w) & (cy < h)
        np.add.at(img, (cy[ok], cx[ok]), (q * wt)[ok])


def true_displacement(
    x_prev: np.ndarray, x_next: np.ndarray, renderer: Renderer, *, step_px: int = 16, nodes: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """True displacement (px) from one frame to the next on a coarse pixel grid.

    The node displacements are interpolated linearly (Delaunay of the nodes at
    the earlier frame) to grid points ``step_px/2 + k step_px``: the Eulerian
    field at the earlier frame, the convention of PIV on the pair. Outside the
    network's hull: NaN.

    Returns
    -------
    x_px, y_px : 1-D grid centres (columns, rows)
    u_px, v_px : (ny, nx) float32 displacements along columns and rows
    """
    from scipy.interpolate import LinearNDInterpolator

    h, w = renderer.shape
    gx = np.arange(step_px / 2.0, w, step_px)
    gy = np.arange(step_px / 2.0, h, step_px)
    sel = slice(None) if nodes is None else nodes
    a = renderer.to_px(x_prev[sel])
    d = renderer.scale * (x_next[sel] - x_prev[sel])
    interp = LinearNDInterpolator(a, d, fill_value=np.nan)
    xx, yy = np.meshgrid(gx, gy)
    uv = interp(xx, yy)
    return gx, gy, uv[..., 0].astype(np.float32), uv[..., 1].astype(np.float32)


def mean_areal_hencky(x_prev: np.ndarray, x_next: np.ndarray, *, nodes: np.ndarray | None = None) -> float:
    """True per-step areal Hencky strain: area-weighted mean of 0.5 ln J over Delaunay triangles.

    Triangles of the earlier positions (slivers below 1e-6 of the mean area
    dropped); J is the ratio of each triangle's area after/before.
    """
    from scipy.spatial import Delaunay

    sel = slice(None) if nodes is None else nodes
    a, b = x_prev[sel], x_next[sel]
    tri = Delaunay(a).simplices

    def areas(p):
        u = p[tri[:, 1]] - p[tri[:, 0]]
        v = p[tri[:, 2]] - p[tri[:, 0]]
        return 0.5 * (u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])

    a0, a1 = areas(a), areas(b)
    ok = (np.abs(a0) > 1e-6 * np.mean(np.abs(a0))) & (a1 / np.where(a0 == 0, 1, a0) > 0)
    j = a1[ok] / a0[ok]
    wgt = np.abs(a0[ok])
    return float(np.sum(wgt * 0.5 * np.log(j)) / np.sum(wgt))
