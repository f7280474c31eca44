"""Live mode: pick up TIFFs as the microscope writes them into a folder.

A file is taken once it is complete: its size and mtime have not changed for
``settle_s`` *and* tifffile can open it and decode its frames. Files are
taken in natural order (``frame2`` before ``frame10``) among those complete
at each poll, each exactly once. A file that cannot be used (unreadable
after settling, wrong shape or dtype) is skipped, logged and counted in
``counts['bad_files']`` (looked at again if it changes later): a live
stream survives it. The run ends when the
stop file appears (after every complete file has been taken) or when no new
file has arrived for ``timeout_s``.

A multi-page stack that the microscope appends to is followed page by page:
a taken file that grows is looked at again once it settles, and only its new
frames are yielded. A file whose newest frame is still all zeros (space
preallocated, pixels not written yet) is waited for, up to
``PREALLOCATED_WAIT_S`` or ``10 * settle_s``, before it is taken as it is.
"""

from __future__ import annotations

import fnmatch
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from gelstream.acquisition.checks import FrameCounter, natural_key, robust_mean
from gelstream.acquisition.tiff_layout import TiffFrameReader, TiffLayout, inspect_tiff_file
from gelstream.contract.frame import Frame
from gelstream.errors import InputError

log = logging.getLogger(__name__)

PREALLOCATED_WAIT_S = 10.0
"""How long a file whose newest frame is all zeros is given for its pixels to arrive, at least, s."""


class FolderWatchSource:
    """Frames from TIFF files appearing in a folder.

    Parameters
    ----------
    folder : str or Path
        The folder the microscope writes into (must exist).
    interval_s : float, optional
        Frame interval; None takes it from the first file's metadata, else 1 s
        is an error (a live run needs its interval).
    uncaging_time_s : float
        ``Frame.time_s = index * interval_s - uncaging_time_s``.
    pattern : str
        Glob of the file names to take (case-insensitive: ``*.tif*`` takes ``IMG_001.TIF``).
    stop_file : str
        Name of the file whose appearance ends the run.
    timeout_s : float
        End the run when no new file arrived for this long.
    settle_s : float
        A file is complete once unchanged this long (and readable).
    poll_s : float
        Polling period.
    channel : int, optional
        Channel (C index) to analyse from multi-channel files.
    uncaging_channel : int, optional
        Channel whose per-frame robust mean is each frame's ``uncaging_signal`` (default: the analysed
        image's); a file without it is skipped and counted like any unusable file.

    Notes
    -----
    ``shape`` and ``dtype`` are those of the first complete file, so reading
    them waits for it (up to ``timeout_s``).
    """

    def __init__(
        self,
        folder: str | Path,
        *,
        interval_s: float | None = None,
        uncaging_time_s: float = 0.0,
        pattern: str = "*.tif*",
        stop_file: str = "STOP",
        timeout_s: float = 60.0,
        settle_s: float = 0.5,
        poll_s: float = 0.1,
        channel: int | None = None,
        uncaging_channel: int | None = None,
    ) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(f"{self.folder}: watch folder does not exist: create it or fix source.path")
        self.pattern, self.stop_file = pattern, stop_file
        self.timeout_s, self.settle_s, self.poll_s = float(timeout_s), float(settle_s), float(poll_s)
        self.uncaging_time_s = float(uncaging_time_s)
        self.channel, self.uncaging_channel = channel, uncaging_channel
        self._uncaging_of: dict[Path, TiffLayout] = {}  # analysed layout's path -> the uncaging channel's layout
        self._interval = interval_s
        self.n_frames: int | None = None
        self.truth_meta: dict[str, Any] = {}
        self._counter = FrameCounter(str(self.folder))
        self._unreadable = 0  # complete files that could not be read when their turn came
        self._bad: dict[str, tuple[int, int]] = {}  # skipped file -> (size, mtime_ns) when skipped
        self._taken: set[str] = set()
        self._seen: dict[str, tuple[int, int, float]] = {}  # name -> (size, mtime_ns, stable since)
        self._ready: list[tuple[TiffLayout, int]] = []  # (layout, first frame not yet yielded)
        self._done_frames: dict[str, int] = {}  # taken file -> frames queued from it so far
        self._taken_sig: dict[str, tuple[int, int]] = {}  # taken file -> (size, mtime_ns) when last taken
        self._first: TiffLayout | None = None
        self._last_new = time.monotonic()
        self._stopped = False

    # -- first file: shape, dtype, interval -------------------------------------------------
    def _wait_first(self) -> TiffLayout:
        while self._first is None:
            if self._poll() or self._first is not None:
                break
            if time.monotonic() - self._last_new > self.timeout_s:
                break
            time.sleep(self.poll_s)
        if self._first is None:
            raise InputError(f"{self.folder}: no complete TIFF arrived within timeout_s={self.timeout_s:g}")
        return self._first

    @property
    def shape(self) -> tuple[int, int]:
        """Frame shape of the first complete file (waits for it)."""
        return self._wait_first().shape

    @property
    def dtype(self) -> np.dtype:
        """Pixel dtype of the first complete file (waits for it)."""
        return self._wait_first().dtype

    @property
    def interval_s(self) -> float:
        """The scene's interval, else the first file's metadata interval."""
        if self._interval is not None:
            return float(self._interval)
        first = self._wait_first()
        if first.interval_s is None:
            raise InputError(f"{first.path}: the file gives no frame interval: set interval_s in the scene")
        return float(first.interval_s)

    @property
    def counts(self) -> dict[str, int]:
        """Frames yielded and flagged, files skipped as unusable."""
        return {**self._counter.counts, "bad_files": len(self._bad), "unreadable_files": self._unreadable}

    # -- polling ----------------------------------------------------------------------------
    def _complete(self, path: Path) -> TiffLayout | None:
        try:
            lay = inspect_tiff_file(path, channel=self.channel)
            if lay.n_frames < lay.n_promised:  # still being written: every declared frame must be there
                raise InputError(f"{path}: {lay.n_frames} of the {lay.n_promised} frames it declares are written")
            with TiffFrameReader(lay) as reader:
                last = reader.read(lay.n_frames - 1)  # decodes: a half-written page fails here
            if self.uncaging_channel is not None:
                from gelstream.acquisition.tiff import uncaging_layouts

                ulay = uncaging_layouts([lay], self.uncaging_channel)[0]  # type: ignore[index]
                with TiffFrameReader(ulay) as reader:
                    reader.read(ulay.n_frames - 1)
                self._uncaging_of[lay.path] = ulay
        except InputError as err:
            return _Unusable(str(err))  # type: ignore[return-value]
        if not np.any(last):  # preallocated and not written yet, or a truly black frame: wait a while
            return _Waiting(lay)  # type: ignore[return-value]
        return lay

    def _poll(self) -> bool:
        """Move files that became complete to the ready queue; True when the stop file is there."""
        now = time.monotonic()
        stop = (self.folder / self.stop_file).exists()
        try:
            entries = sorted(self.folder.iterdir(), key=lambda p: natural_key(p.name))
        except OSError as err:
            raise InputError(f"{self.folder}: cannot list the watch folder ({err})") from None
        for p in entries:
            name = p.name
            if name == self.stop_file or not fnmatch.fnmatch(name.lower(), self.pattern.lower()):
                continue
            try:
                st = p.stat()
            except OSError:
                continue
            sig = (st.st_size, st.st_mtime_ns)
            if name in self._taken and name not in self._bad:
                if self._taken_sig.get(name) == sig:
                    continue  # taken and unchanged; a taken file that changes is followed (it grows)
            if name in self._bad:
                if self._bad[name] == sig:
                    continue
                del self._bad[name]  # written to again after we gave up: look again
                self._taken.discard(name)
                log.info("%s changed after being skipped: looking at it again", p)
            prev = self._seen.get(name)
            if prev is None or prev[:2] != sig:
                self._seen[name] = (*sig, now)
                self._last_new = now
                continue
            if now - prev[2] < self.settle_s or st.st_size == 0:
                continue
            lay = self._complete(p)
            if isinstance(lay, _Waiting):
                if now - prev[2] < max(PREALLOCATED_WAIT_S, 10 * self.settle_s) and not stop:
                    continue
                lay = lay.layout  # waited long enough: the zeros are the data
            if isinstance(lay, _Unusable):
                if name in self._taken:  # a followed file mid-append: wait, bounded like any file
                    if stop or now - prev[2] > 4 * self.settle_s + 1.0:
                        self._seen.pop(name, None)
                        self._taken_sig[name] = sig
                        log.warning("%s changed after it was taken but cannot be read again (%s): its new frames "
                                    "are not taken", p, lay.reason)
                    continue
                # the writer is done, or the file has not changed for long: skip it until it changes
                if stop or now - prev[2] > 4 * self.settle_s + 1.0:
                    self._skip(name, sig, lay.reason)
                continue
            if self._first is not None and (lay.shape != self._first.shape or lay.dtype != self._first.dtype):
                self._skip(
                    name,
                    sig,
                    f"{p}: frames {lay.shape} {lay.dtype} differ from the first file's "
                    f"{self._first.shape} {self._first.dtype}",
                )
                continue
            start = self._done_frames.get(name, 0)
            self._taken.add(name)
            self._taken_sig[name] = sig
            self._seen.pop(name, None)
            self._first = self._first or lay
            if lay.n_frames > start:
                if start:
                    log.info("%s grew to %d frames: taking frames %d..", p, lay.n_frames, start)
                self._ready.append((lay, start))
                self._done_frames[name] = lay.n_frames
        return stop

    def _skip(self, name: str, sig: tuple[int, int], reason: str) -> None:
        self._taken.add(name)
        self._bad[name] = sig
        log.warning("skipped (counted in bad_files): %s", reason)

    def __iter__(self) -> Iterator[Frame]:
        index = 0
        interval = self.interval_s  # waits for the first file
        while True:
            stop = self._poll()
            while self._ready:
                lay, start = self._ready.pop(0)
                try:  # read the new frames first: the file may be moved away or damaged meanwhile
                    with TiffFrameReader(lay) as reader:
                        images = [np.array(reader.read(k)) for k in range(start, lay.n_frames)]
                    ulay = self._uncaging_of.pop(lay.path, None)
                    if ulay is not None:
                        with TiffFrameReader(ulay) as reader:
                            signals = [robust_mean(reader.read(k)) for k in range(start, ulay.n_frames)]
                    else:
                        signals = [robust_mean(im) for im in images]
                except (InputError, OSError) as err:
                    self._unreadable += 1
                    log.warning("skipped (counted in unreadable_files): %s: %s", lay.path, err)
                    continue
                for image, signal in zip(images, signals, strict=True):
                    self._counter.see(index, image, where=f" ({lay.path.name})")
                    yield Frame(
                        index=index,
                        time_s=index * interval - self.uncaging_time_s,
                        image=image,
                        wall_time=time.time(),
                        uncaging_signal=signal,
                    )
                    index += 1
            if stop:
                # a file that is still settling when STOP appears is waited for, bounded by settle_s
                if not any(n not in self._bad for n in self._seen):
                    log.info("%s: stop file %s seen, %d frames", self.folder, self.stop_file, index)
                    return
            if time.monotonic() - self._last_new > self.timeout_s:
                log.info("%s: no new file for %.3g s, %d frames", self.folder, self.timeout_s, index)
                return
            time.sleep(self.poll_s)

    def close(self) -> None:
        """Nothing held between frames (idempotent)."""


class _Unusable:
    def __init__(self, reason: str) -> None:
        self.reason = reason


class _Waiting:
    def __init__(self, layout: TiffLayout) -> None:
        self.layout = layout
