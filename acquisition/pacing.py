"""Replay pacing: real time, a multiple of real time, or as fast as consumed."""

from __future__ import annotations

import time
from typing import Literal

from gelstream.errors import bad_value

PacingMode = Literal["realtime", "speed", "max"]
PACING_MODES = ("realtime", "speed", "max")


class Pacer:
    """Release frame ``i`` no earlier than ``t0 + i * interval_s / speed``.

    With ``mode='max'`` nothing waits: a source is a generator, so it produces
    the next frame only when the consumer asks for it (backpressure, nothing
    dropped). The clock starts at the first `wait` call.

    Parameters
    ----------
    mode : {'realtime', 'speed', 'max'}
        Pacing mode.
    interval_s : float
        Frame interval, s.
    speed : float
        Replay speed multiplier, used by ``mode='speed'`` (``realtime`` is speed 1).
    """

    def __init__(self, mode: str, *, interval_s: float, speed: float = 1.0) -> None:
        if mode not in PACING_MODES:
            raise bad_value("pacing", mode, f"choose one of {list(PACING_MODES)}")
        if not speed > 0:
            raise bad_value("speed", speed, "give a replay speed multiplier > 0")
        self.mode = mode
        self.period_s = 0.0 if mode == "max" else interval_s / (speed if mode == "speed" else 1.0)
        self._t0: float | None = None

    def wait(self, i: int) -> None:
        """Sleep until frame ``i`` (0-based count of frames released) is due."""
        if self.period_s <= 0:
            return
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now
        delay = self._t0 + i * self.period_s - now
        if delay > 0:
            time.sleep(delay)
