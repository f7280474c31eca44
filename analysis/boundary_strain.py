"""Boundary Hencky strain from the segmented gel area.

Step strain ``0.5 ln(A_{i+1} / A_i)``, summed over steps: the total is
``0.5 ln(A_n / A_0)`` whatever the path. Signs follow the rest of gelstream
(contraction is negative), i.e. this is ``-0.5 ln(A_i/A_{i+1})`` of the paper's
Methods. The paper's own discrete form, ``sum (sqrt(A_i) - sqrt(A_{i+1}))/sqrt(A_i)``,
is its first-order version; `paper_step` returns it with our sign.
"""

from __future__ import annotations

import math

import numpy as np


def hencky_step(area_prev: float, area_next: float) -> float:
    """``0.5 ln(A_next / A_prev)``; NaN when either area is not positive and finite."""
    if not (np.isfinite(area_prev) and np.isfinite(area_next) and area_prev > 0 and area_next > 0):
        return float("nan")
    return 0.5 * math.log(area_next / area_prev)


def paper_step(area_prev: float, area_next: float) -> float:
    """The paper's ``(sqrt(A_next) - sqrt(A_prev)) / sqrt(A_prev)`` (sign: contraction negative)."""
    if not (np.isfinite(area_prev) and np.isfinite(area_next) and area_prev > 0 and area_next >= 0):
        return float("nan")
    return (math.sqrt(area_next) - math.sqrt(area_prev)) / math.sqrt(area_prev)


def cumulative(areas: np.ndarray, *, form: str = "log") -> np.ndarray:
    """Cumulative boundary strain of an area series (0 at the first good area).

    A frame without a gel (area 0 or NaN) adds nothing; the next step is taken
    from the last good area, as `BoundaryStrain` does live.

    Parameters
    ----------
    areas : numpy.ndarray
        Gel area per frame.
    form : {'log', 'paper'}
        ``0.5 ln`` ratio steps or the paper's sqrt steps.
    """
    b = BoundaryStrain()
    out = np.zeros(len(areas))
    for i, a in enumerate(np.asarray(areas, dtype=np.float64)):
        b.add(a)
        out[i] = b.cum if form == "log" else b.cum_paper
    return out


class BoundaryStrain:
    """Running boundary Hencky strain over a stream of areas.

    A frame with no gel (area 0 or NaN) adds nothing and is counted; the next
    step is taken from the last good area.
    """

    def __init__(self) -> None:
        self.cum = 0.0
        self.cum_paper = 0.0
        self.last_area: float | None = None
        self.n_missing = 0

    def add(self, area: float) -> float:
        """Add one frame's area; return the running ``boundary_hencky_cum``."""
        if not (np.isfinite(area) and area > 0):
            self.n_missing += 1
            return self.cum
        if self.last_area is not None:
            self.cum += hencky_step(self.last_area, area)
            self.cum_paper += paper_step(self.last_area, area)
        self.last_area = float(area)
        return self.cum
