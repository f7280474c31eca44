"""Per-frame work started in a thread as the frame arrives, taken by the aggregator when the frame's turn comes."""

from __future__ import annotations

from typing import Any

from .stage import MAX_PENDING, stage_logger

log = stage_logger("aggregator")  # its warnings are the aggregator's


class FramePrep:
    """A frame's image-only analysis started in a thread as it arrives (`OnlineAnalysis.frame_job`).

    The frame comes from the source about one PIV time before its pair's field, so its statistics and
    mask (OpenCV leaves Python's lock) are computed while the main loop records and analyses the frames
    before it; the analysis then takes them (`prepared`) instead of computing them inline. Their values
    are what the inline path computes; a frame whose work is missing or failed is done the usual way.
    """

    MAX_HELD = 4 * MAX_PENDING

    def __init__(self) -> None:
        self._pool: Any = None
        self._futures: dict[int, Any] = {}

    def submit(self, seq: int, job: Any) -> None:
        """Start ``job()`` for frame ``seq``."""
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="frame-prep")
        while len(self._futures) >= self.MAX_HELD:  # frames never analysed (a run that ends in gaps): bounded
            self._futures.pop(next(iter(self._futures))).cancel()
        self._futures[seq] = self._pool.submit(job)

    def prepared(self, seq: int) -> Any:
        """Frame ``seq``'s `PreparedFrame` (waits for it; None when there is none); forgets the frame."""
        fut = self._futures.pop(seq, None)
        if fut is None:
            return None
        try:
            return fut.result()
        except Exception as err:  # done inline instead
            log.warning("frame seq=%d: its image analysis beforehand failed (%s: %s): done inline", seq,
                        type(err).__name__, err)
            return None

    def close(self) -> None:
        """Drop what is left and stop the thread."""
        for fut in self._futures.values():
            fut.cancel()
        self._futures.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


__all__ = ["FramePrep"]
