"""Synthetic fluorescence frames of a gel of known shape (for segmentation and pathway tests)."""

from __future__ import annotations

import cv2
import numpy as np

SIZE = 256
WALLS = (32.0, 224.0)


def render(mask: np.ndarray, *, seed: int = 0, noise: float = 0.03, outside_walls_bright: bool = False) -> np.ndarray:
    """uint16 frame: textured bright gel where ``mask``, dim background, camera noise."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random(mask.shape).astype(np.float32), (0, 0), 1.5)
    tex = (tex - tex.min()) / np.ptp(tex)
    img = 0.1 + mask * (0.5 + 0.4 * tex)
    if outside_walls_bright:
        img[:, : int(WALLS[0]) - 4] = 0.8
        img[:, int(WALLS[1]) + 5 :] = 0.8
    img = img + rng.normal(0, noise, mask.shape)
    return np.clip(img * 4000, 0, 65535).astype(np.uint16)


def _grid():
    return np.mgrid[0:SIZE, 0:SIZE].astype(float)


def slab(*, y0=70, y1=186, x0=None, x1=None) -> np.ndarray:
    y, x = _grid()
    x0 = WALLS[0] if x0 is None else x0
    x1 = WALLS[1] if x1 is None else x1
    return (y >= y0) & (y < y1) & (x >= x0) & (x <= x1)


def hourglass(neck=0.35) -> np.ndarray:
    y, x = _grid()
    mid = (WALLS[0] + WALLS[1]) / 2
    half = 58 * (1 - (1 - neck) * np.exp(-(((x - mid) / 35) ** 2)))
    return (np.abs(y - 128) < half) & (x >= WALLS[0]) & (x <= WALLS[1])


def with_hole() -> np.ndarray:
    y, x = _grid()
    return slab() & ~((((x - 128) / 25) ** 2 + ((y - 128) / 14) ** 2) < 1)


def split() -> np.ndarray:
    _, x = _grid()
    return slab() & ~((x > 115) & (x < 141))
