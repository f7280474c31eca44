"""The aggregator's bookkeeping, without sockets: the `ReorderBuffer` that joins frames and fields by seq.

Frames come from the source, fields from the workers, in any order. The buffer has two cursors:

- **frames** are released for recording in seq order as soon as they are contiguous: recording never
  waits for analysis. A seq whose frame is missing is waited for (``gap_wait_s`` without progress, or
  while fewer than ``max_pending`` frames are held after it), then skipped: a gap, reported.
- **pairs** are released for analysis in seq order, each once its frame is recorded: with its field, or
  without one for seq 0, for a seq the source said has no field (``alone``: a frame sent alone, or the
  run-stop's ``unanalysed``), at the end (``force``), or when more than ``max_pending`` recorded frames
  wait (never while the source's flow-control window holds). The source keeps every pair until its
  result is confirmed, so a field is never waited for by time here. A field for a seq already released
  is counted (``late_results``) and dropped.

Time is given by the caller (``now``), so every rule is testable without sleeping.
"""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass
from typing import Generic, TypeVar

log = logging.getLogger("gelstream.aggregator")
F = TypeVar("F")  # a frame
R = TypeVar("R")  # a worker's result


@dataclass(frozen=True)
class Analysis(Generic[F, R]):
    """A seq released for analysis: its recorded frame and its field result (None: analyse the frame alone)."""

    seq: int
    frame: F
    result: R | None


class ReorderBuffer(Generic[F, R]):
    """Joins frames and results by seq; releases frames, then analyses, in order.

    Parameters
    ----------
    max_pending : int
        Most seqs held (frames not yet recorded, fields and frames awaiting each other) before the
        oldest missing one is given up.
    gap_wait_s : float
        How long a missing frame (or a missing field, while no field arrives at all) is waited for, s.
    """

    def __init__(self, *, max_pending: int = 64, gap_wait_s: float = 21.0) -> None:
        self.max_pending = max_pending
        self.gap_wait_s = gap_wait_s
        self.next_frame = 0
        self.next_pair = 0
        self.frames: dict[int, F] = {}  # arrived, not yet recorded
        self.recorded: dict[int, F] = {}  # recorded, awaiting analysis
        self.results: dict[int, R] = {}
        self.alone: set[int] = set()
        self.seen: set[int] = set()  # seqs whose frame was recorded
        self.forced: set[int] = set()  # seqs released without the field they waited for (`fields_missing`)
        self.counts: Counter = Counter()
        self._frame_stall: float | None = None

    def start_at(self, seq: int) -> None:
        """Continue a run at ``seq``: every earlier seq is recorded and analysed (a resume)."""
        self.next_frame = self.next_pair = seq
        self.seen.update(range(seq))

    # --- intake ---------------------------------------------------------------------------------
    def held(self) -> int:
        """Seqs held: frames not yet recorded, recorded frames awaiting their field, fields awaiting their frame."""
        return len(self.frames) + len(self.recorded) + len([s for s in self.results if s not in self.recorded])

    def add_frame(self, seq: int, frame: F, *, alone: bool = False) -> bool:
        """Take a frame; ``alone``: no field will come for it. False when it is a duplicate (dropped)."""
        if alone:
            self.mark_alone([seq])
        if seq < self.next_frame or seq in self.frames:
            if not alone:
                self.counts["duplicate_seq"] += 1
            return False
        self.frames[seq] = frame
        self.counts["pending_peak"] = max(self.counts["pending_peak"], self.held())
        return True

    def add_result(self, seq: int, result: R) -> bool:
        """Take a worker's result; False when its seq was analysed already or it is a duplicate (dropped)."""
        if seq < self.next_pair or seq in self.results or seq == 0:
            self.counts["late_results" if seq < self.next_pair else "duplicate_seq"] += 1
            return False
        self.results[seq] = result
        self.counts["pending_peak"] = max(self.counts["pending_peak"], self.held())
        return True

    def mark_alone(self, seqs: list[int]) -> None:
        """No field will come for these seqs (the source gave their pairs up)."""
        self.alone.update(s for s in seqs if s >= self.next_pair)

    # --- release --------------------------------------------------------------------------------
    def frames_out(self, now: float, *, force: bool = False) -> list[tuple[int, F]]:
        """Frames to record now, in seq order (a missing one is skipped once given up: a gap)."""
        out: list[tuple[int, F]] = []
        while self.frames:
            if self.next_frame not in self.frames:
                self._frame_stall = self._frame_stall if self._frame_stall is not None else now
                if not (force or len(self.frames) > self.max_pending or now - self._frame_stall > self.gap_wait_s):
                    break
                first = self.next_frame
                self.next_frame = min(self.frames)
                self.counts["gap_frames"] += self.next_frame - first
                log.warning("seq %d..%d missing: skipped (reported as a gap)", first, self.next_frame - 1)
                for s in range(first, self.next_frame):  # no frame: nothing to analyse either
                    self.alone.discard(s)
                    self.results.pop(s, None)
            self._frame_stall = None
            seq = self.next_frame
            frame = self.frames.pop(seq)
            self.next_frame += 1
            self.seen.add(seq)
            self.recorded[seq] = frame
            out.append((seq, frame))
        return out

    def pairs_out(self, *, force: bool = False, limit: int | None = None) -> list[Analysis[F, R]]:
        """Recorded seqs to analyse now, in seq order, each with its field or (given up, alone) without.

        ``limit``: at most this many (the rest stay for the next call).
        """
        out: list[Analysis[F, R]] = []
        while self.next_pair < self.next_frame and (limit is None or len(out) < limit):
            seq = self.next_pair
            if seq not in self.recorded:  # skipped as a gap
                self.next_pair += 1
                continue
            result = self.results.pop(seq, None)
            if result is None and seq != 0 and seq not in self.alone:
                if not (force or len(self.recorded) > self.max_pending):
                    break
                self.counts["fields_missing"] += 1
                self.forced.add(seq)
                log.warning("seq %d: no field after %d frames recorded: recorded without analysis", seq,
                            len(self.recorded))
            self.alone.discard(seq)
            out.append(Analysis(seq, self.recorded.pop(seq), result))
            self.next_pair += 1
        return out

    def waiting_for(self) -> int | None:
        """The seq whose frame or field holds the release up (None when nothing is held)."""
        if self.frames and self.next_frame not in self.frames:
            return self.next_frame
        if self.recorded:
            return self.next_pair
        return None


__all__ = ["Analysis", "ReorderBuffer"]
