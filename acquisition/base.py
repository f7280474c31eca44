"""What every frame source provides."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, Protocol, runtime_checkable

import numpy as np

from gelstream.contract.frame import Frame


@runtime_checkable
class FrameSource(Protocol):
    """A finite or live sequence of frames of one shape and dtype.

    Attributes
    ----------
    shape : tuple[int, int]
        Frame shape (rows, cols), known before the first frame.
    dtype : numpy.dtype
        Frame dtype.
    interval_s : float
        Frame interval in seconds.
    n_frames : int or None
        Number of frames, None for a live source.
    truth_meta : dict
        Run-level ground truth for simulated sources (e.g. ``detach_frame``),
        else empty.
    """

    shape: tuple[int, int]
    dtype: np.dtype
    interval_s: float
    n_frames: int | None
    truth_meta: dict[str, Any]

    def __iter__(self) -> Iterator[Frame]: ...

    def close(self) -> None: ...
