"""Known deformations for the analysis tests: exact affine fields and textured images warped by F."""

from __future__ import annotations

import cv2
import numpy as np

from gelstream.analysis.vectorfield import VectorField


def rot(phi: float) -> np.ndarray:
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s], [s, c]])


# name -> F (acting on (x, y) column vectors; x along columns, y along rows)
CASES = {
    "isotropic": np.diag([0.99, 0.99]),
    "uniaxial": np.diag([0.97, 1.0]),
    "pure_shear": np.diag([1.02, 1 / 1.02]),
    "simple_shear": np.array([[1.0, 0.02], [0.0, 1.0]]),
    "rotation": rot(np.deg2rad(1.0)),
}


def green_lagrange(F: np.ndarray) -> np.ndarray:
    return 0.5 * (F.T @ F - np.eye(2))


def affine_field(F: np.ndarray, *, n: int = 24, spacing: float = 16.0, center: float | None = None,
                 noise_px: float = 0.0, rng: np.random.Generator | None = None) -> VectorField:
    """Displacement u(X) = (F - I)(X - c) on an n x n grid (exact, optionally with noise)."""
    x = (np.arange(n) * spacing + spacing / 2).astype(np.float32)
    y = x.copy()
    c = float(x.mean()) if center is None else center
    gx, gy = np.meshgrid(x.astype(np.float64) - c, y.astype(np.float64) - c)
    A = F - np.eye(2)
    u = A[0, 0] * gx + A[0, 1] * gy
    v = A[1, 0] * gx + A[1, 1] * gy
    if noise_px:
        u = u + rng.normal(0, noise_px, u.shape)
        v = v + rng.normal(0, noise_px, v.shape)
    valid = np.ones(u.shape, bool)
    return VectorField(x=x, y=y, u=u.astype(np.float32), v=v.astype(np.float32), valid=valid,
                       quality=np.ones(u.shape, np.float32), settings={"engine": "exact"})


def texture(size: int, *, seed: int = 0, blob_px: float = 1.5, density: float = 0.02) -> np.ndarray:
    """Fluorescence-like random texture (float32, ~[0, 1])."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    n = int(density * size * size)
    ys, xs = rng.integers(0, size, n), rng.integers(0, size, n)
    img[ys, xs] = rng.uniform(0.5, 1.0, n).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), blob_px)
    return img / img.max()


def warped_sequence(F: np.ndarray, n_frames: int, *, size: int = 256, seed: int = 0) -> list[np.ndarray]:
    """Frames k = 0..n-1 of a texture deformed by F^k about the frame centre.

    The texture is made larger and cropped so that no border fill enters the frame.
    """
    big = 2 * size
    tex = texture(big, seed=seed)
    c = (big - 1) / 2.0
    off = (big - size) // 2
    frames = []
    Fk = np.eye(2)
    for _ in range(n_frames):
        M = np.hstack([Fk, (np.array([c, c]) - Fk @ np.array([c, c]))[:, None]])
        w = cv2.warpAffine(tex, M, (big, big), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT)
        frames.append(w[off:off + size, off:off + size].copy())
        Fk = F @ Fk
    return frames


def swirl_step(px: np.ndarray, py: np.ndarray, *, center: float, omega: float = 0.02, a0: float = -0.01,
               spot: tuple[float, float] = (0.6, 0.5), width: float = 0.15, size: float = 1.0):
    """One step of a rotating, heterogeneous flow: a rigid rotation by ``omega`` rad about ``center``
    plus a Gaussian spot of isotropic contraction (rate ``a0`` per step) fixed in the lab at
    ``spot`` (fractions of ``size``). Returns the displacement (u, v) at the points."""
    dx, dy = px - center, py - center
    sx, sy = spot[0] * size, spot[1] * size
    g = np.exp(-((px - sx) ** 2 + (py - sy) ** 2) / (2 * (width * size) ** 2))
    u = -omega * dy + a0 * g * (px - sx)
    v = omega * dx + a0 * g * (py - sy)
    return u, v


def swirl_truth(n: int, spacing: float, n_steps: int, **kw):
    """Exact fields on the grid for each step and the exact accumulated 0.5 ln J per material point
    (points followed analytically; gradients by central differences of the analytic map, h = 1e-3 px)."""
    x = np.arange(n) * spacing + spacing / 2
    size = n * spacing
    c = float(x.mean())
    gx, gy = np.meshgrid(x, x)
    px, py = gx.copy(), gy.copy()
    cum = np.zeros_like(px)
    fields = []
    h = 1e-3
    for _ in range(n_steps):
        u, v = swirl_step(gx, gy, center=c, size=size, **kw)
        fields.append(VectorField(x=x.astype(np.float32), y=x.astype(np.float32), u=u.astype(np.float32),
                                  v=v.astype(np.float32), valid=np.ones(u.shape, bool),
                                  quality=np.ones(u.shape, np.float32)))
        up, vp = swirl_step(px, py, center=c, size=size, **kw)
        uxp, vxp = swirl_step(px + h, py, center=c, size=size, **kw)
        uxm, vxm = swirl_step(px - h, py, center=c, size=size, **kw)
        uyp, vyp = swirl_step(px, py + h, center=c, size=size, **kw)
        uym, vym = swirl_step(px, py - h, center=c, size=size, **kw)
        ux, vx = (uxp - uxm) / (2 * h), (vxp - vxm) / (2 * h)
        uy, vy = (uyp - uym) / (2 * h), (vyp - vym) / (2 * h)
        cum += 0.5 * np.log1p(ux + vy + ux * vy - uy * vx)
        px, py = px + up, py + vp
    return fields, cum, (gx, gy, c)
