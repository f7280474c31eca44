"""Incremental (per frame pair) analysis driven by the aggregator.

`OnlineAnalysis` keeps the state the metrics need (accumulated strain,
correlation history, baselines) and returns, per update, the scalar metrics,
the maps and any events detected. First version: areal Hencky strain only;
the full metrics chain replaces the internals, keeping this interface.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .events import Event
from .strain import hencky_areal_mean
from .vectorfield import VectorField


@dataclass(frozen=True)
class OnlineUpdate:
    """What one `OnlineAnalysis.update` returns.

    Attributes
    ----------
    metrics : dict[str, float]
        Scalars for ``/metrics/<name>`` (NaN where undefined).
    maps : dict[str, numpy.ndarray]
        Per-pair maps (strain fields on the PIV grid, the gel mask on the image grid).
    events : list[Event]
        Events detected at this update.
    """

    metrics: dict[str, float]
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    events: list[Event] = field(default_factory=list)


class OnlineAnalysis:
    """Per-pair metrics with the state they need, configured once per run.

    Parameters
    ----------
    interval_s : float
        Frame interval, s.
    boundary : {'pinned', 'free'}
        Boundary kind; a free scene runs no wall detector.
    walls_px : tuple of float or None
        Left and right wall columns, px (pinned only).
    events : sequence of str
        Event detectors to run.
    **options
        Numerical options (strain_fit_k, j_min, anisotropy_floor, order,
        intermittency, history_frames, boundary_strain, G, eta, zeta, beta_per_s,
        stall_k_sd, stall_m_frames, baseline_frames).
    """

    def __init__(
        self,
        *,
        interval_s: float,
        boundary: str = "free",
        walls_px: tuple[float, float] | None = None,
        events: Sequence[str] = (),
        **options: float | int | bool,
    ) -> None:
        self.interval_s = float(interval_s)
        self.boundary = boundary
        self.walls_px = walls_px
        self.events = tuple(events)
        self.options = dict(options)
        self._cum = 0.0

    def update(self, field: VectorField, image: np.ndarray | None, *, index: int, time_s: float) -> OnlineUpdate:
        """Add the pair ending at frame ``index`` and return its metrics."""
        h = hencky_areal_mean(field)
        if np.isfinite(h):
            self._cum += h
        return OnlineUpdate(
            metrics={"hencky_areal": h, "hencky_areal_cum": self._cum, "valid_fraction": field.valid_fraction}
        )

    def finish(self) -> list[Event]:
        """Events that need the whole run (called once at the end)."""
        return []
