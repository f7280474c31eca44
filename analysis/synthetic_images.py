"""Synthetic image pairs with a known displacement field (like ``trackpy.artificial``).

Two textures: PIV-like particle images, and filament-like images (random
curved fibres, as in a fluorescent actin network). Both are rendered
analytically: every particle or fibre sample is a pixel-integrated Gaussian
(erf), and frame ``b`` is rendered from the same objects moved by the field,
so the truth is exact (no image interpolation).

Convention (the same as `gelstream.analysis.piv`): a field ``u(X, Y)``,
``v(X, Y)`` gives the displacement, in px, of the material that sits at
column ``X``, row ``Y`` of frame ``a``; +u along columns, +v along rows.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value

from .kernels import synth_splat_gaussians

Field = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class SyntheticPair:
    """Two frames and the exact field that maps the first onto the second.

    Attributes
    ----------
    frame_a, frame_b : numpy.ndarray
        The frames (float32 in [0, ~1], or the requested dtype).
    field : callable
        ``field(X, Y) -> (u, v)``, px, in frame-``a`` coordinates.
    name : str
        Short description (texture and field).
    """

    frame_a: np.ndarray
    frame_b: np.ndarray
    field: Field
    name: str

    def truth(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True ``(u, v)`` on the grid ``x`` (columns), ``y`` (rows), each ``(len(y), len(x))``."""
        gx, gy = np.meshgrid(np.asarray(x, float), np.asarray(y, float))
        u, v = self.field(gx, gy)
        return np.broadcast_to(u, gx.shape).astype(float), np.broadcast_to(v, gx.shape).astype(float)


def uniform_field(du: float, dv: float) -> Field:
    """A uniform shift ``(du, dv)`` px."""
    return lambda x, y: (np.full_like(x, du, dtype=float), np.full_like(y, dv, dtype=float))


def contraction_field(a: float, x0: float, y0: float) -> Field:
    """Isotropic contraction ``u = -a (X - x0)``, ``v = -a (Y - y0)`` (``a > 0`` contracts)."""
    return lambda x, y: (-a * (x - x0), -a * (y - y0))


def rotation_field(angle_rad: float, x0: float, y0: float) -> Field:
    """Rigid rotation by ``angle_rad`` about ``(x0, y0)`` (exact, not linearised)."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)

    def f(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx, dy = x - x0, y - y0
        return (c * dx - s * dy - dx, s * dx + c * dy - dy)

    return f


def zero_field() -> Field:
    """No displacement."""
    return uniform_field(0.0, 0.0)


def render_points(
    shape: tuple[int, int], x: np.ndarray, y: np.ndarray, *, intensity: np.ndarray | float = 1.0, sigma_px: float = 1.0
) -> np.ndarray:
    """Render Gaussian spots, integrated over each pixel, into a float32 image.

    Parameters
    ----------
    shape : tuple of int
        ``(rows, cols)``.
    x, y : numpy.ndarray
        Spot centres, px (column, row; pixel ``j`` covers ``[j - 0.5, j + 0.5)``).
    intensity : float or numpy.ndarray
        Integrated brightness of each spot.
    sigma_px : float
        Gaussian standard deviation, px.

    Returns
    -------
    numpy.ndarray
        float32 image; spots partly outside are clipped by the frame edge.
    """
    x = np.asarray(x, float).ravel()
    amp = np.broadcast_to(np.asarray(intensity, float), x.shape)
    return synth_splat_gaussians(shape, x, np.asarray(y, float).ravel(), amp, sigma_px).astype(np.float32)


def _finish(img: np.ndarray, peak: float, noise_std: float, rng: np.random.Generator, dtype: np.dtype | None):
    img = img / peak
    if noise_std > 0:
        img = img + rng.normal(0.0, noise_std, img.shape).astype(np.float32)
    if dtype is None:
        return img.astype(np.float32)
    dtype = np.dtype(dtype)
    if np.issubdtype(dtype, np.integer):
        top = min(np.iinfo(dtype).max, 4095)
        return np.clip(np.rint(img * 0.8 * top + 0.05 * top), 0, np.iinfo(dtype).max).astype(dtype)
    return img.astype(dtype)


def _check(shape: tuple[int, int]) -> tuple[int, int]:
    if len(shape) != 2 or min(shape) < 1:
        raise bad_value("shape", shape, "give (rows, cols), both >= 1")
    return int(shape[0]), int(shape[1])


def particle_pair(
    shape: tuple[int, int],
    field: Field,
    *,
    density_ppp: float = 0.03,
    sigma_px: float = 1.0,
    noise_std: float = 0.02,
    seed: int = 0,
    dtype: np.dtype | None = None,
    name: str = "particles",
) -> SyntheticPair:
    """A PIV particle-image pair whose second frame is the first moved by ``field``.

    Parameters
    ----------
    shape : tuple of int
        ``(rows, cols)``.
    field : callable
        ``field(X, Y) -> (u, v)`` in px (see `uniform_field`, `contraction_field`, ...).
    density_ppp : float
        Particles per pixel.
    sigma_px : float
        Particle image Gaussian sigma, px (e^-2 diameter = 4 sigma).
    noise_std : float
        Additive Gaussian camera noise, relative to the particle peak (1).
    seed : int
        Seed of the generator (`numpy.random.default_rng`).
    dtype : numpy dtype, optional
        Output dtype; integers are scaled to 12 bits (uint16 default range).

    Returns
    -------
    SyntheticPair
    """
    h, w = _check(shape)
    rng = np.random.default_rng(seed)
    margin = 80.0
    area = (h + 2 * margin) * (w + 2 * margin)
    n = rng.poisson(density_ppp * area)
    x = rng.uniform(-margin, w + margin, n)
    y = rng.uniform(-margin, h + margin, n)
    amp = rng.uniform(0.6, 1.0, n) * 2 * np.pi * sigma_px**2
    u, v = field(x, y)
    a = render_points((h, w), x, y, intensity=amp, sigma_px=sigma_px)
    b = render_points((h, w), x + u, y + v, intensity=amp, sigma_px=sigma_px)
    peak = 1.0
    return SyntheticPair(
        _finish(a, peak, noise_std, rng, dtype), _finish(b, peak, noise_std, rng, dtype), field, name
    )


def filament_pair(
    shape: tuple[int, int],
    field: Field,
    *,
    density: float = 0.004,
    length_px: float = 60.0,
    sigma_px: float = 1.2,
    noise_std: float = 0.02,
    seed: int = 0,
    dtype: np.dtype | None = None,
    name: str = "filaments",
) -> SyntheticPair:
    """A pair of filament-like textures (random curved fibres), the second moved by ``field``.

    Parameters
    ----------
    shape : tuple of int
        ``(rows, cols)``.
    field : callable
        ``field(X, Y) -> (u, v)`` in px.
    density : float
        Fibres per pixel of area.
    length_px : float
        Mean fibre length, px (exponentially distributed, at least 8 px).
    sigma_px : float
        Fibre cross-section Gaussian sigma, px.
    noise_std, seed, dtype :
        As in `particle_pair`.

    Returns
    -------
    SyntheticPair
    """
    h, w = _check(shape)
    rng = np.random.default_rng(seed)
    margin = 80.0
    area = (h + 2 * margin) * (w + 2 * margin)
    n = rng.poisson(density * area)
    step = 1.0
    lengths = np.maximum(8.0, rng.exponential(length_px, n))
    counts = np.ceil(lengths / step).astype(np.int64)
    fib = np.repeat(np.arange(n), counts)
    start = np.cumsum(counts) - counts
    k = np.arange(counts.sum()) - start[fib]
    theta0 = rng.uniform(0, 2 * np.pi, n)
    curv = rng.normal(0.0, 0.01, n)
    theta = theta0[fib] + curv[fib] * k * step
    # positions by cumulative sum of unit steps along the (slowly turning) direction
    dx = np.cos(theta) * step
    dy = np.sin(theta) * step
    cx = np.cumsum(dx)
    cy = np.cumsum(dy)
    cx -= np.repeat(cx[start], counts)
    cy -= np.repeat(cy[start], counts)
    x = cx + rng.uniform(-margin, w + margin, n)[fib]
    y = cy + rng.uniform(-margin, h + margin, n)[fib]
    amp = rng.uniform(0.3, 1.0, n)[fib] * step * np.sqrt(2 * np.pi) * sigma_px * 0.5
    u, v = field(x, y)
    a = render_points((h, w), x, y, intensity=amp, sigma_px=sigma_px)
    b = render_points((h, w), x + u, y + v, intensity=amp, sigma_px=sigma_px)
    peak = max(float(np.percentile(a, 99.5)), 1e-6)
    return SyntheticPair(
        _finish(a, peak, noise_std, rng, dtype), _finish(b, peak, noise_std, rng, dtype), field, name
    )
