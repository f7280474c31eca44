"""Detected events as analysis returns them."""

from __future__ import annotations

from dataclasses import dataclass

EVENT_KINDS = ("stall_end", "detachment", "hourglass", "local_rupture", "global_rupture")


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
        In [0, 1].
    detail : str
        Short human-readable reason.
    """

    kind: str
    frame: int
    time_s: float
    confidence: float
    detail: str = ""
