"""The displacement field that PIV and optical-flow engines return."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class VectorField:
    """A displacement field sampled on a regular grid of window centres.

    Attributes
    ----------
    x : numpy.ndarray
        1-D grid centres along columns, in px (length ``nx``).
    y : numpy.ndarray
        1-D grid centres along rows, in px (length ``ny``).
    u : numpy.ndarray
        Displacement along columns, px per frame pair, shape ``(ny, nx)``, float32.
        NaN where nothing could be measured.
    v : numpy.ndarray
        Displacement along rows, px per frame pair, shape ``(ny, nx)``, float32.
    valid : numpy.ndarray
        Bool ``(ny, nx)``: True where the vector passed validation. Replaced
        (interpolated) vectors are finite but ``valid`` is False.
    quality : numpy.ndarray
        Float32 ``(ny, nx)``: the engine's peak measure (peak ratio for PIV,
        a confidence in [0, 1] for optical flow); NaN where undefined.
    settings : dict
        The exact settings used (engine, preset, windows, passes, ...).
    """

    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    v: np.ndarray
    valid: np.ndarray
    quality: np.ndarray
    settings: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        shape = (len(self.y), len(self.x))
        for name in ("u", "v", "valid", "quality"):
            arr = getattr(self, name)
            if arr.shape != shape:
                raise ValueError(
                    f"VectorField.{name} has shape {arr.shape}, expected {shape} from len(y), len(x)"
                )

    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape ``(ny, nx)``."""
        return (len(self.y), len(self.x))

    @property
    def spacing_px(self) -> tuple[float, float]:
        """Grid spacing ``(dy, dx)`` in px (NaN for a single row/column)."""
        dy = float(self.y[1] - self.y[0]) if len(self.y) > 1 else float("nan")
        dx = float(self.x[1] - self.x[0]) if len(self.x) > 1 else float("nan")
        return (dy, dx)

    @property
    def valid_fraction(self) -> float:
        """Fraction of vectors that passed validation (0 for an empty grid)."""
        return float(self.valid.mean()) if self.valid.size else 0.0
