"""Working memory of the PIV engine: keep the blocks a pair frees for the next pair.

A pair allocates and frees the same large arrays every time (window spectra, correlation planes,
warped frames: 1-70 MB each). glibc hands blocks above its mmap threshold back to the kernel when they
are freed and trims the top of its heap, so the next pair takes a page fault on every 4 KiB page of
them again, and the kernel zeroes each one: ~3 500 faults per pair, measured at 512² (balanced) and at
2048² (fast), 10-25 % of a pair's time (``docs/piv.md``, session 5). Raising glibc's mmap and trim
thresholds (``mallopt``) keeps those blocks in the heap, where the next pair reuses them: no faults, and
the process keeps its high-water mark (what it needed for its largest pair) instead of returning it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
KEEP_BYTES = 1 << 30
"""Blocks up to this size come from the heap, and up to this much free memory stays at its top."""

_done: bool | None = None


def keep_working_memory() -> bool:
    """Ask glibc (once per process) to keep freed blocks for reuse instead of returning them to the kernel.

    The engine calls it on its first pair. Only the allocator's thresholds change: every allocation is
    served as before, and memory the process does not use again stays mapped (its RSS holds at the
    largest pair's need). Elsewhere than glibc (macOS, musl, Windows) nothing is done.

    Returns
    -------
    bool
        True when glibc accepted both thresholds (now or on an earlier call).
    """
    global _done
    if _done is None:
        _done = False
        if sys.platform.startswith("linux"):
            try:
                libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                mallopt = libc.mallopt
            except (OSError, AttributeError):
                return False
            mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
            _done = bool(mallopt(_M_MMAP_THRESHOLD, KEEP_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, KEEP_BYTES))
    return _done
