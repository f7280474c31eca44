"""Give the C heap's free pages back to the system now and then (glibc ``malloc_trim``).

The aggregator holds each frame from its arrival until its pair's field comes. Those buffers are
allocated by other threads (ZeroMQ's I/O thread receives the messages, the frame-prep thread segments
the frames), so they live in glibc's per-thread arenas, which return memory to the system only from the
top of each arena. When the backlog shrinks after a peak, its pages stay resident and the process keeps
the size of its largest backlog so far: measured in the 512² soak, RSS rose with every new peak
(a ratchet) while the bytes in use stayed level. ``malloc_trim(0)`` releases the free pages of every
arena, so the resident size follows what is held. Elsewhere (no glibc) `HeapTrim.tick` does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys
import time

log = logging.getLogger(__name__)

TRIM_EVERY_S = 5.0
"""Seconds between trims: a trim of a few MiB takes well under a millisecond; the first after a large
backlog tens of milliseconds."""


def _malloc_trim():
    """glibc's ``malloc_trim``, or None where there is none."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        fn = libc.malloc_trim
    except (OSError, AttributeError):  # musl and other C libraries have no malloc_trim
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


class HeapTrim:
    """Call `tick` in a loop: at most once every ``every_s`` it returns the C heap's free pages.

    Parameters
    ----------
    every_s : float
        Shortest interval between two trims, s.
    """

    def __init__(self, every_s: float = TRIM_EVERY_S) -> None:
        self.every_s = float(every_s)
        self._trim = _malloc_trim()
        self._next = time.monotonic() + self.every_s
        self.trims = 0
        self.seconds = 0.0

    @property
    def available(self) -> bool:
        """Whether this C library can trim (glibc)."""
        return self._trim is not None

    def tick(self) -> bool:
        """Trim when ``every_s`` has passed since the last trim; True when it trimmed."""
        if self._trim is None or time.monotonic() < self._next:
            return False
        t0 = time.monotonic()
        self._trim(0)
        self.seconds += time.monotonic() - t0
        self.trims += 1
        self._next = time.monotonic() + self.every_s
        return True
