"""Checks every source applies to its frames: dtype, shape, NaN/inf, blank.

Frames with NaN/inf pixels or no contrast (blank, constant, saturated) are
*yielded*, not refused: a stream must survive them. The source counts them in
its ``counts`` mapping (``nonfinite_frames``, ``blank_frames``) and logs one
line per frame for the first ten; the analysis downstream decides what such a pair is worth.
A dtype or shape that cannot be analysed at all is an `InputError`.
"""

from __future__ import annotations

import logging
import re

import numpy as np

from gelstream.errors import InputError

log = logging.getLogger(__name__)

SUPPORTED_DTYPES = tuple(
    np.dtype(t) for t in ("uint8", "uint16", "uint32", "int8", "int16", "int32", "float32", "float64")
)


ROBUST_TRIM = 0.1  # fraction of the pixels cut at each end by `robust_mean`
ROBUST_MAX_SAMPLES = 1 << 18  # a larger frame is subsampled on a regular stride


def robust_mean(image: np.ndarray) -> float:
    """Trimmed mean of a frame: ``ROBUST_TRIM`` of the pixels cut at each end, NaN/inf ignored.

    The per-frame signal of the uncaging channel (``Frame.uncaging_signal``): a few hot or saturated
    pixels do not move it. Frames over ``ROBUST_MAX_SAMPLES`` pixels are read on a regular stride.

    Parameters
    ----------
    image : numpy.ndarray
        Any real dtype.

    Returns
    -------
    float
        NaN when no pixel is finite.
    """
    a = np.asarray(image).ravel()
    a = a[:: max(1, a.size // ROBUST_MAX_SAMPLES)].astype(np.float64)
    a = a[np.isfinite(a)]
    return trimmed_mean(a, ROBUST_TRIM) if a.size else float("nan")


def trimmed_mean(a: np.ndarray, proportion: float) -> float:
    """`scipy.stats.trim_mean` of a 1-D array, the same steps (so the same float), without importing scipy.stats.

    scipy.stats costs ~0.5 s of import in every stage that reads a frame's signal (source, aggregator,
    the replay's probe), on the pipeline's start-up path; tests compare the two.
    """
    n = a.size
    low = int(proportion * n)
    high = n - low
    if low > high:
        raise ValueError("Proportion too big.")
    return float(np.mean(np.partition(a, (low, high - 1))[low:high]))


def natural_key(name: str) -> list[object]:
    """Sort key that orders ``frame2`` before ``frame10`` (case-insensitive)."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", name)]


def check_dtype(dtype: np.dtype, *, origin: str) -> np.dtype:
    """Return ``dtype`` if frames of it can be analysed, else raise `InputError`.

    Parameters
    ----------
    dtype : numpy.dtype
        Pixel dtype.
    origin : str
        File (or source) named in the error.
    """
    dtype = np.dtype(dtype)
    if dtype not in SUPPORTED_DTYPES:
        raise InputError(
            f"{origin}: pixel dtype {dtype} is not supported: convert to one of "
            f"{', '.join(str(d) for d in SUPPORTED_DTYPES)} (mono, real-valued)"
        )
    return dtype


def check_mono_shape(shape: tuple[int, ...], *, origin: str, axes: str = "") -> tuple[int, int]:
    """Return ``(rows, cols)`` of a single-channel frame shape, else raise `InputError`."""
    if len(shape) == 3 and shape[-1] in (3, 4) and (not axes or axes.endswith("S")):
        kind = "RGB" if shape[-1] == 3 else "RGBA"
        raise InputError(
            f"{origin}: frames are {kind} (shape {shape}) but a mono image is expected: "
            "save a single channel (e.g. the fluorescence channel) as grayscale"
        )
    if len(shape) != 2:
        raise InputError(f"{origin}: a frame has shape {shape}, expected 2-D (rows, cols)")
    if min(shape) < 1:
        raise InputError(f"{origin}: a frame has empty shape {shape}")
    return (int(shape[0]), int(shape[1]))


def frame_flags(image: np.ndarray) -> tuple[str, ...]:
    """Problems of one frame that do not stop the stream.

    Returns
    -------
    tuple of str
        ``'nonfinite'`` if any pixel is NaN or inf, ``'blank'`` if the finite
        pixels have no contrast (all equal, or none finite); empty if fine.
    """
    flags: list[str] = []
    if image.dtype.kind == "f":
        finite = np.isfinite(image)
        if not finite.all():
            flags.append("nonfinite")
            vals = image[finite]
            if vals.size == 0 or vals.min() == vals.max():
                flags.append("blank")
            return tuple(flags)
    if image.size == 0 or image.min() == image.max():
        flags.append("blank")
    return tuple(flags)


LOG_FIRST = 10  # flagged frames logged one by one; later ones are only counted


class FrameCounter:
    """Counts flagged frames of one source; logs the first `LOG_FIRST` of them one line each."""

    def __init__(self, origin: str) -> None:
        self.origin = origin
        self.counts: dict[str, int] = {"frames": 0, "nonfinite_frames": 0, "blank_frames": 0}
        self._logged = 0

    def see(self, index: int, image: np.ndarray, *, where: str = "") -> tuple[str, ...]:
        """Count ``image`` (frame ``index``) and return its flags."""
        self.counts["frames"] += 1
        flags = frame_flags(image)
        for flag in flags:
            self.counts[f"{flag}_frames"] += 1
        if flags:
            self._logged += 1
            if self._logged <= LOG_FIRST:
                log.warning("%s: frame %d%s is %s (yielded, counted)", self.origin, index, where, " and ".join(flags))
            if self._logged == LOG_FIRST:
                log.warning("%s: further flagged frames are counted, not logged", self.origin)
        return flags
