"""A sink that cannot stall the analysis: the wrapped sink runs in its own thread behind a bounded queue.

The aggregator calls `BackgroundSink` like any sink; every call only queues the
work and returns. A worker thread feeds the wrapped sink in the same order.
While fewer than ``max_images`` frames and pair results (and ``max_bytes`` of their arrays) wait,
they go in whole.
When the wrapped sink falls further behind (a slow disk, a live viewer's
gRPC server, a busy machine), the images are dropped and only the numbers go
on: a frame becomes its scalars (`write_frame_scalars`), a pair result its
metrics and scalar truth (`write_result_scalars`). Events, time-origin shifts
and the run-stop are never dropped, and neither is any result's metrics: the
recording always holds every series point the archive holds. The drops are
counted (`run_stop_counts`, merged into the run-stop by the aggregator).

Only sinks whose records may be thinned go behind it (the rerun recording);
``run.h5``, the archive, is written inline and never dropped from.

`BackgroundSink.deferred` builds the wrapped sink in the thread itself (the rerun sink: importing rerun
and opening its file take ~0.5 s that would otherwise come before the run's first pair). Until it is
open, everything waits in the queue whole (nothing is dropped for the wait: the image bounds start
counting once the sink is open); the thread opens it at once when a result arrives, when half the bounds
are queued, at `run_stop_counts`/`close`, or ``open_after_s`` after it was made, whichever comes first.
A sink that cannot be opened drops what was queued for it, counted (``<name>_open_failed``,
``<name>_sink_errors``); the run goes on without it.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gelstream.analysis.events import Event
from gelstream.errors import bad_value
from gelstream.stream.frame import Frame
from gelstream.stream.results import PairResult

log = logging.getLogger(__name__)

MAX_IMAGES = 256
"""Default bound: frames and pair results with their images that may wait for the wrapped sink ..."""
MAX_BYTES = 16 * 2**20
"""... and the bytes of their arrays (~20 frames and pairs of 512², ~2 s of a soak; a 2048² uint16 frame is 8 MiB).

At the source's full speed the rerun thread falls behind and the queue sits at this bound, so the bound is
what the queue adds to the aggregator's memory: at 64 MiB it filled over the first few thousand frames of
the soak (gc objects +1.6 a frame, RSS +10-15 MiB per 1 000 frames, flat with ``--no-rerun``)."""
MAX_ITEMS = 100_000
"""Past this many waiting items of any kind (the numbers of ~4 000 pairs) a call waits: results are never dropped."""
DRAIN_S = 2.0
"""At the end of a run, how long the images still queued may take before the rest are dropped (counted)."""
CLOSE_TIMEOUT_S = 120.0
"""Longest `close` waits for the queue to drain and the wrapped sink to close."""
OPEN_AFTER_S = 1.0
"""A deferred sink is opened at the latest this long after it was made (or earlier, see the module docstring)."""


@dataclasses.dataclass(frozen=True)
class FrameScalars:
    """What is kept of a frame whose image was dropped."""

    index: int
    time_s: float
    uncaging_signal: float | None = None


def result_scalars(result: PairResult) -> PairResult:
    """The pair result without its field, maps and array-valued truth (what is kept when images drop)."""
    return dataclasses.replace(result, field=None, maps={}, truth=_scalar_truth(result.truth))  # type: ignore[arg-type]


def _scalar_truth(truth: dict[str, Any]) -> dict[str, Any]:
    """The scalars of a frame's truth: all the wrapped (rerun) sink logs of it."""
    return {k: v for k, v in truth.items() if np.ndim(v) == 0}


def _light_frame(frame: Frame) -> Frame:
    """The frame as queued: its image and scalars, not the truth's full-frame arrays.

    A simulated frame's truth holds its displacement fields (2 x 4 bytes per pixel, four times a
    uint16 image): queued, they would hold several times the bytes `max_bytes` counts.
    """
    if not frame.truth or all(np.ndim(v) == 0 for v in frame.truth.values()):
        return frame
    return dataclasses.replace(frame, truth=_scalar_truth(frame.truth))


def _light_result(result: PairResult) -> PairResult:
    """The pair result as queued: field, metrics, maps and scalar truth (the truth's arrays stay behind)."""
    if not result.truth or all(np.ndim(v) == 0 for v in result.truth.values()):
        return result
    return dataclasses.replace(result, truth=_scalar_truth(result.truth))


def _result_bytes(result: PairResult) -> int:
    f = result.field
    arrays = [*result.maps.values(), *(getattr(f, k, None) for k in ("u", "v", "valid", "quality"))]
    return max(1, sum(np.asarray(a).nbytes for a in arrays if a is not None))


class BackgroundSink:
    """Run ``inner`` in its own thread behind a bounded queue (see the module docstring).

    Parameters
    ----------
    inner : Sink
        The wrapped sink. It must provide ``write_frame_scalars(FrameScalars)`` and
        ``write_result_scalars(PairResult)`` besides the `Sink` methods.
    max_images : int
        Frames and results with images that may wait; beyond, images are dropped.
    max_bytes : int
        The same bound on the bytes of their arrays.
    name : str
        Prefix of the counters (``<name>_frames_dropped`` …) and the thread's name.
    close_timeout_s : float
        Longest `close` waits for the queue to drain.
    """

    def __init__(self, inner: Any, *, max_images: int = MAX_IMAGES, max_bytes: int = MAX_BYTES, name: str = "rerun",
                 close_timeout_s: float = CLOSE_TIMEOUT_S, _factory: Callable[[], Any] | None = None,
                 _path: Path | None = None, _open_after_s: float = OPEN_AFTER_S) -> None:  # fmt: skip
        for key, value in (("max_images", max_images), ("max_bytes", max_bytes)):
            if value < 1:
                raise bad_value(key, value, "give at least 1 (the images that may wait for the sink)")
        self.max_bytes = int(max_bytes)
        self.inner = inner
        self.path: Path = inner.path if inner is not None else Path(_path)  # type: ignore[arg-type]
        self._factory = _factory
        self._open_after_s = float(_open_after_s)
        self._go = threading.Event()  # a deferred sink: open it now
        if inner is not None:
            self._go.set()
        self.opened = threading.Event()  # the wrapped sink is open (or failed to open)
        self.open_s: float | None = None  # seconds the thread took to open it
        self.name = name
        self.max_images = int(max_images)
        self.close_timeout_s = float(close_timeout_s)
        self.counts: Counter = Counter()
        self._queue: deque[tuple[str, Any, int]] = deque()
        self._heavy = 0  # queued items that carry images
        self._heavy_bytes = 0
        self._cv = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"{name}-sink", daemon=True)
        self._thread.start()

    @classmethod
    def deferred(cls, factory: Callable[[], Any], path: Path, *, open_after_s: float = OPEN_AFTER_S,
                 **options: Any) -> BackgroundSink:
        """A `BackgroundSink` whose wrapped sink ``factory()`` builds in the sink's own thread (module docstring).

        ``path``: the file the sink will write (known before it is open). ``options``: as `BackgroundSink`.
        """
        return cls(None, _factory=factory, _path=path, _open_after_s=open_after_s, **options)

    def __getattr__(self, name: str) -> Any:
        # read-only attributes of the wrapped sink (``server_uri``, ``live`` …); `__init__` sets ``inner`` first.
        # A deferred sink not open yet has none (so ``hasattr`` never waits for it).
        if name.startswith("_") or name == "inner" or self.inner is None:
            raise AttributeError(name)
        return getattr(self.inner, name)

    # --- the aggregator's side ----------------------------------------------------------------------
    def _put(self, kind: str, item: Any, *, heavy: int = 0) -> None:
        with self._cv:
            while len(self._queue) >= MAX_ITEMS and self._thread.is_alive():
                self.counts[f"{self.name}_waits"] += 1
                self._cv.wait(0.1)
            self._queue.append((kind, item, heavy))
            self._heavy += heavy > 0
            self._heavy_bytes += heavy
            self.counts[f"{self.name}_queue_peak"] = max(self.counts[f"{self.name}_queue_peak"], self._heavy)
            self._cv.notify_all()

    def _room(self) -> bool:
        with self._cv:
            if not self.opened.is_set():  # a deferred sink: nothing is dropped for its opening
                if 2 * self._heavy >= self.max_images or 2 * self._heavy_bytes >= self.max_bytes:
                    self._go.set()
                return True
            return self._heavy < self.max_images and self._heavy_bytes < self.max_bytes

    def write_frame(self, frame: Frame) -> None:
        """Queue the frame, or only its scalars when `max_images` wait already."""
        if self._closed:
            return
        if self._room():
            self._put("frame", _light_frame(frame), heavy=max(1, np.asarray(frame.image).nbytes))
            return
        self.counts[f"{self.name}_frames_dropped"] += 1
        self._put("frame_scalars", FrameScalars(frame.index, frame.time_s, frame.uncaging_signal))

    def write_result(self, result: PairResult) -> None:
        """Queue the pair result, or only its metrics when `max_images` wait already (never dropped)."""
        if self._closed:
            return
        self._go.set()  # a deferred sink opens once the run's first pair is out of the way
        if self._room():
            self._put("result", _light_result(result), heavy=_result_bytes(result))
            return
        self.counts[f"{self.name}_pair_images_dropped"] += 1
        self._put("result_scalars", result_scalars(result))

    def write_event(self, event: Event) -> None:
        """Queue an event (never dropped)."""
        if not self._closed:
            self._put("event", event)

    def set_time_origin(self, offset_s: float) -> None:
        """Queue the time-origin shift, in order with the records before it."""
        if not self._closed and (self.inner is None or hasattr(self.inner, "set_time_origin")):
            self._put("time_origin", float(offset_s))

    def write_offline(self, arrays: dict[str, Any]) -> None:
        """Queue the whole-run arrays for a wrapped sink that keeps them."""
        if not self._closed and (self.inner is None or hasattr(self.inner, "write_offline")):
            self._put("offline", arrays)

    def run_stop_counts(self, drain_s: float | None = None) -> dict[str, int]:
        """Drain, then the counters for the run-stop (``<name>_frames_dropped``, ``<name>_pair_images_dropped``, …).

        Called once at the end of the run, before the run-stop is written: waits up to ``drain_s``
        (default `DRAIN_S`) for the images still queued, then drops the images of what is left (their
        numbers stay queued), so the counts are final and `close` has only numbers left to write.
        """
        self._go.set()
        self.opened.wait(self.close_timeout_s)  # the drain time is for the images, not for the opening
        deadline = time.monotonic() + (DRAIN_S if drain_s is None else float(drain_s))
        with self._cv:
            while self._heavy and time.monotonic() < deadline and self._thread.is_alive():
                self._cv.wait(min(0.1, max(0.0, deadline - time.monotonic())))
            self._thin_queue()
        return {k: int(v) for k, v in self.counts.items()}

    def _thin_queue(self) -> None:
        """Replace every queued item that carries images by its numbers (caller holds the lock)."""
        for i, (kind, item, heavy) in enumerate(self._queue):
            if kind == "frame":
                self._queue[i] = ("frame_scalars", FrameScalars(item.index, item.time_s, item.uncaging_signal), 0)
                self.counts[f"{self.name}_frames_dropped"] += 1
            elif kind == "result":
                self._queue[i] = ("result_scalars", result_scalars(item), 0)
                self.counts[f"{self.name}_pair_images_dropped"] += 1
            else:
                continue
            self._heavy -= heavy > 0
            self._heavy_bytes -= heavy

    def pending(self) -> int:
        """Items waiting for the wrapped sink."""
        with self._cv:
            return len(self._queue)

    def close(self, run_stop: dict[str, Any]) -> None:
        """Let the wrapped sink take every queued item, close it with ``run_stop``, stop the thread (idempotent)."""
        if self._closed:
            return
        self._put("close", run_stop)
        self._go.set()
        self._closed = True
        self._thread.join(self.close_timeout_s)
        if self._thread.is_alive():
            log.error("%s sink: still busy after %.0f s at close (%d items left): left to finish alone",
                      self.name, self.close_timeout_s, self.pending())

    # --- the thread's side --------------------------------------------------------------------------
    def _failed(self, call: str, err: Exception) -> None:
        self.counts[f"{self.name}_sink_errors"] += 1
        if self.counts[f"{self.name}_sink_errors"] <= 5:
            log.error("%s sink: %s failed: %s: %s", self.name, call, type(err).__name__, err)

    def _open(self) -> bool:
        """Build a deferred wrapped sink (when told to, or `OPEN_AFTER_S` after it was made); False if it failed."""
        if self.inner is None:
            self._go.wait(self._open_after_s)
            t = time.perf_counter()
            try:
                self.inner = self._factory()  # type: ignore[misc]
            except Exception as err:
                self._failed("open", err)
                self.counts[f"{self.name}_open_failed"] += 1
                return False
            finally:
                self.open_s = time.perf_counter() - t
                self.opened.set()
            log.info("%s sink open in %.2f s (in its thread)", self.name, self.open_s)
        self.opened.set()
        return True

    def _run(self) -> None:
        if not self._open():
            self._discard()
            return
        calls = {"frame": "write_frame", "result": "write_result", "frame_scalars": "write_frame_scalars",
                 "result_scalars": "write_result_scalars", "event": "write_event",
                 "time_origin": "set_time_origin", "offline": "write_offline", "close": "close"}  # fmt: skip
        while True:
            with self._cv:
                while not self._queue:
                    self._cv.wait()
                kind, item, heavy = self._queue.popleft()
            try:
                call = getattr(self.inner, calls[kind], None)
                if call is not None or kind not in ("time_origin", "offline"):  # optional for a wrapped sink
                    call(item)  # type: ignore[misc]
            except Exception as err:  # one bad record must not end the recording
                self._failed(calls[kind], err)
                if kind == "result":  # its images failed: its numbers still go in
                    try:
                        self.inner.write_result_scalars(result_scalars(item))
                    except Exception as err2:
                        self._failed("write_result_scalars", err2)
            finally:
                with self._cv:
                    self._heavy -= heavy > 0
                    self._heavy_bytes -= heavy
                    self._cv.notify_all()
            if kind == "close":
                return

    def _discard(self) -> None:
        """A wrapped sink that could not be opened: take every queued item until the close, counted."""
        while True:
            with self._cv:
                while not self._queue:
                    self._cv.wait()
                kind, _, heavy = self._queue.popleft()
                self._heavy -= heavy > 0
                self._heavy_bytes -= heavy
                if kind != "close":
                    self.counts[f"{self.name}_lost_unopened"] += 1
                self._cv.notify_all()
            if kind == "close":
                return
