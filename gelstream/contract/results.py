"""What the worker and aggregator produce per frame pair."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gelstream.analysis.events import Event
from gelstream.analysis.vectorfield import VectorField


@dataclass(frozen=True)
class PairResult:
    """The analysis of the frame pair (index - 1, index), keyed by the later frame.

    Attributes
    ----------
    index : int
        Index of the later frame.
    time_s : float
        Its acquisition time since uncaging, s.
    field : VectorField
        The displacement field of the pair.
    metrics : dict[str, float]
        Scalar metrics of this pair (names as in DESIGN §7 ``/metrics``).
    maps : dict[str, numpy.ndarray]
        Per-pair maps on the PIV grid or image grid (strain fields, masks).
    timings_s : dict[str, float]
        Per-stage wall times, s.
    truth : dict
        Ground truth carried from a simulated source, else empty.
    """

    index: int
    time_s: float
    field: VectorField
    metrics: dict[str, float] = field(default_factory=dict)
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    truth: dict[str, Any] = field(default_factory=dict)


__all__ = ["Event", "PairResult"]
