"""Detected events as analysis returns them."""

from __future__ import annotations

from dataclasses import dataclass

EVENT_KINDS = ("stall_end", "detachment", "hourglass", "local_rupture", "global_rupture", "partial_slip")

CONFIDENCE_MEANING = (
    "confidence in [0.5, 1]: 0.5 + 0.5 * min(1, (margin - 1) / 2), where margin is the evidence over its "
    "threshold (a detachment from the flow: the CUSUM of the wall-to-wall span rate at the firing pair over "
    "its threshold, in noise SDs; otherwise the smallest ratio over the frames that confirmed it); 0.5 = just "
    "at threshold, 1 = at 3x the threshold or more. Calibrated in docs/detection.md: the fraction of true "
    "events among those emitted at each confidence bin."
)
"""What an event's ``confidence`` means (the same for every detector)."""


def confidence_from_margin(margin: float) -> float:
    """Confidence of an event whose evidence is ``margin`` times its threshold (>= 1), see `CONFIDENCE_MEANING`."""
    if not margin == margin:  # NaN
        return 0.5
    return float(min(1.0, max(0.5, 0.5 + 0.5 * (margin - 1.0) / 2.0)))


@dataclass(frozen=True)
class Event:
    """A detected event.

    Attributes
    ----------
    kind : str
        One of `EVENT_KINDS`.
    frame : int
        Frame index at which it happened.
    time_s : float
        Time since uncaging, s.
    confidence : float
        In [0, 1] (see `CONFIDENCE_MEANING`).
    detail : str
        Short human-readable reason.
    emitted_frame : int or None
        Frame at whose arrival the event was emitted live (``>= frame``); None until stamped.
    """

    kind: str
    frame: int
    time_s: float
    confidence: float
    detail: str = ""
    emitted_frame: int | None = None
