"""The frame type every source yields and every stage passes on."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One camera frame with its acquisition times.

    Attributes
    ----------
    index : int
        0-based index in the acquisition (the source's own count, gaps allowed).
    time_s : float
        Acquisition time in seconds since uncaging (negative before the UV flash).
    image : numpy.ndarray
        2-D image (rows, cols), any integer or float dtype, never copied by the
        stream layer.
    wall_time : float
        Unix time (s) at which the source produced the frame.
    truth : dict
        Ground truth for simulated sources, else empty. Keys used by the
        pipeline: ``u_px`` and ``v_px`` (true displacement from the previous
        frame on the frame's pixel grid, or on ``truth_x_px``/``truth_y_px``),
        ``mean_areal_hencky`` (true per-step 0.5 ln J), ``detached`` (bool).
    uncaging_signal : float or None
        Robust mean of the uncaging channel in this frame (of the analysed image when the source has no
        such channel); None: not computed by the source (the source stage computes it from the image).
    """

    index: int
    time_s: float
    image: np.ndarray
    wall_time: float = 0.0
    truth: dict[str, Any] = field(default_factory=dict)
    uncaging_signal: float | None = None
