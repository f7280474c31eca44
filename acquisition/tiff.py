"""TIFF replay: a multi-page TIFF, an ImageJ hyperstack, an OME-TIFF, or a folder of TIFFs.

Frames are read one at a time (memory-mapped when the file's data are
contiguous, page by page otherwise), so a file larger than memory replays.
The frame interval comes from the file's metadata when present (ImageJ
``finterval``, OME ``TimeIncrement`` or plane ``DeltaT``), else from the
scene; a scene value that disagrees with the metadata is logged and the
metadata wins. Neither is an error.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gelstream.acquisition.checks import FrameCounter, natural_key, robust_mean
from gelstream.acquisition.pacing import Pacer
from gelstream.acquisition.tiff_layout import (
    MAX_FRAME_PX,
    TiffFrameReader,
    TiffLayout,
    TiffTruncatedError,
    inspect_tiff_file,
)
from gelstream.contract.frame import Frame
from gelstream.errors import InputError

log = logging.getLogger(__name__)

TIFF_SUFFIXES = (".tif", ".tiff")


@dataclass(frozen=True)
class TiffInfo:
    """What `probe_tiff` finds without reading pixels.

    Attributes
    ----------
    shape : tuple[int, int]
        Frame shape (rows, cols).
    dtype : numpy.dtype
        Pixel dtype.
    n_frames : int
        Number of frames (over all files of a folder).
    interval_s : float or None
        Frame interval from the metadata, None when the file does not say.
    axes : str
        Axes of the (first) file's series, e.g. ``'TYX'``.
    files : tuple[Path, ...]
        The files in replay order.
    """

    shape: tuple[int, int]
    dtype: np.dtype
    n_frames: int
    interval_s: float | None
    axes: str = ""
    files: tuple[Path, ...] = ()


def list_tiff_folder(folder: Path) -> list[Path]:
    """TIFF files of ``folder`` in natural order (``frame2`` before ``frame10``)."""
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in TIFF_SUFFIXES]
    return sorted(files, key=lambda p: natural_key(p.name))


def _layouts(path: Path, **axis_opts: Any) -> list[TiffLayout]:
    path = Path(path)
    try:
        is_dir = path.is_dir()
    except PermissionError:  # a folder on the way that we may not enter
        raise InputError(f"{path}: cannot be read (permission denied): fix its (or its folder's) permissions") from None
    if is_dir:
        files = list_tiff_folder(path)
        if not files:
            raise InputError(f"{path}: folder holds no .tif/.tiff files: give a TIFF file or a folder of TIFFs")
    elif path.exists():
        files = [path]
    else:
        raise InputError(f"{path}: file does not exist: check the path")
    layouts = [inspect_tiff_file(f, **axis_opts) for f in files]
    first = layouts[0]
    for lay in layouts[1:]:
        if lay.shape != first.shape or lay.dtype != first.dtype:
            raise InputError(
                f"{lay.path}: frames of shape {lay.shape} {lay.dtype} differ from {first.path.name} "
                f"({first.shape} {first.dtype}): a folder must hold frames of one shape and dtype"
            )
    return layouts


def uncaging_layouts(
    layouts: list[TiffLayout], uncaging_channel: int | None, **axis_opts: Any
) -> list[TiffLayout] | None:
    """The layouts of the uncaging channel beside the analysed ones (None: no uncaging channel asked).

    Raises
    ------
    InputError
        A file has no channel axis C, or ``uncaging_channel`` is out of its range.
    """
    if uncaging_channel is None:
        return None
    out = []
    for lay in layouts:
        if "C" not in lay.axes:
            raise InputError(
                f"{lay.path}: source.uncaging_channel={uncaging_channel} but the file has no channel axis C "
                f"(axes {lay.axes}): drop uncaging_channel or give a multi-channel file"
            )
        n_c = lay.series_shape[lay.axes.index("C")]
        if not 0 <= uncaging_channel < n_c:
            raise InputError(
                f"{lay.path}: source.uncaging_channel={uncaging_channel} is out of range for C={n_c}: give 0..{n_c - 1}"
            )
        ulay = inspect_tiff_file(lay.path, **{**axis_opts, "channel": uncaging_channel})
        if ulay.n_promised != lay.n_promised:
            raise InputError(f"{lay.path}: channel {uncaging_channel} has {ulay.n_promised} frames, "
                             f"not {lay.n_promised}")
        out.append(ulay)
    return out


def probe_tiff(
    path: str | Path,
    *,
    time_axis: str | None = None,
    channel: int | None = None,
    z_index: int | None = None,
    uncaging_channel: int | None = None,
) -> TiffInfo:
    """Shape, dtype, frame count and metadata interval of a TIFF or folder of TIFFs.

    Parameters
    ----------
    path : str or Path
        A TIFF file or a folder of TIFFs.
    time_axis, channel, z_index : optional
        Axis choices for hyperstacks (see `inspect_tiff_file`).
    uncaging_channel : int, optional
        Checked to exist beside ``channel`` (see `uncaging_layouts`).

    Returns
    -------
    TiffInfo

    Raises
    ------
    InputError
        One line naming the file and what is wrong with it.
    """
    layouts = _layouts(Path(path), time_axis=time_axis, channel=channel, z_index=z_index)
    uncaging_layouts(layouts[:1], uncaging_channel, time_axis=time_axis, z_index=z_index)
    first = layouts[0]
    return TiffInfo(
        shape=first.shape,
        dtype=first.dtype,
        n_frames=sum(lay.n_frames for lay in layouts),
        interval_s=first.interval_s,
        axes=first.axes,
        files=tuple(lay.path for lay in layouts),
    )


def resolve_interval(meta_s: float | None, scene_s: float | None, *, origin: str) -> float:
    """The frame interval: metadata first, else the scene, else an `InputError`."""
    if meta_s is not None:
        if scene_s is not None and not math.isclose(meta_s, scene_s, rel_tol=1e-3):
            log.warning("%s: metadata interval %.6g s used; scene interval_s=%.6g s ignored", origin, meta_s, scene_s)
        return float(meta_s)
    if scene_s is not None:
        return float(scene_s)
    raise InputError(f"{origin}: the file gives no frame interval: set interval_s in the scene (seconds)")


class TiffSource:
    """Replays a TIFF file or a folder of TIFFs as `Frame` objects.

    Parameters
    ----------
    path : str or Path
        A TIFF file or a folder of TIFFs.
    interval_s : float, optional
        Interval used when the metadata give none.
    uncaging_time_s : float
        Acquisition time of the UV flash since the first frame; ``Frame.time_s``
        is ``index * interval_s - uncaging_time_s``, or the OME-TIFF's own
        per-plane ``DeltaT`` (since the first frame) minus ``uncaging_time_s``
        when the file records every frame's time.
    pacing : {'realtime', 'speed', 'max'}
        See `Pacer`; ``'max'`` yields only when the consumer asks (backpressure).
    speed : float
        Speed multiplier for ``pacing='speed'``.
    time_axis, channel, z_index : optional
        Axis choices for hyperstacks.
    uncaging_channel : int, optional
        Channel whose per-frame robust mean is each frame's ``uncaging_signal`` (default: the analysed
        image's); its pixels are read, never yielded.
    max_frame_px : int
        Frames of more than ``max_frame_px**2`` pixels are refused before anything is read.

    Attributes
    ----------
    counts : dict[str, int]
        ``frames``, ``nonfinite_frames``, ``blank_frames`` yielded so far.
    n_promised : int
        Frames the files' metadata declare; ``n_frames`` counts those whose data are in the files.
    truncated : dict or None
        After the replay: ``{"promised": P, "read": R}`` when fewer frames could be read than promised
        (a truncated or damaged file, or one cut during the replay), else None.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        interval_s: float | None = None,
        uncaging_time_s: float = 0.0,
        pacing: str = "max",
        speed: float = 1.0,
        time_axis: str | None = None,
        channel: int | None = None,
        z_index: int | None = None,
        uncaging_channel: int | None = None,
        max_frame_px: int = MAX_FRAME_PX,
    ) -> None:
        self.path = Path(path)
        self._layouts = _layouts(self.path, time_axis=time_axis, channel=channel, z_index=z_index,
                                 max_frame_px=max_frame_px)
        self._uncaging = uncaging_layouts(self._layouts, uncaging_channel, time_axis=time_axis, z_index=z_index,
                                          max_frame_px=max_frame_px)
        first = self._layouts[0]
        self.shape: tuple[int, int] = first.shape
        self.dtype: np.dtype = first.dtype
        self.n_frames: int | None = sum(lay.n_frames for lay in self._layouts)
        self.n_promised: int = sum(lay.n_promised for lay in self._layouts)
        self.truncated: dict[str, int] | None = None
        for lay in self._layouts:
            if lay.n_frames < lay.n_promised:
                log.warning("%s: truncated TIFF: %d of the %d frames its metadata declare are in the file; "
                            "replaying those", lay.path, lay.n_frames, lay.n_promised)
        self.interval_s: float = resolve_interval(first.interval_s, interval_s, origin=str(self.path))
        self.uncaging_time_s = float(uncaging_time_s)
        self.truth_meta: dict[str, Any] = {}
        self._pacer = Pacer(pacing, interval_s=self.interval_s, speed=speed)
        self._counter = FrameCounter(str(self.path))
        self._reader: TiffFrameReader | None = None
        self._uncaging_reader: TiffFrameReader | None = None

    @property
    def counts(self) -> dict[str, int]:
        """Frames yielded and flagged so far."""
        return dict(self._counter.counts)

    start_index: int = 0
    """Frames before this index are neither read nor yielded (a resumed replay, `gelstream.stream.resume`)."""

    def __iter__(self) -> Iterator[Frame]:
        index = 0
        for n, lay in enumerate(self._layouts):
            self._reader = TiffFrameReader(lay)
            self._uncaging_reader = TiffFrameReader(self._uncaging[n]) if self._uncaging else None
            n_readable = lay.n_frames if not self._uncaging else min(lay.n_frames, self._uncaging[n].n_frames)
            try:
                for k in range(n_readable):
                    if index < self.start_index:
                        index += 1
                        continue
                    try:
                        image = self._reader.read(k)
                        signal = robust_mean(self._uncaging_reader.read(k) if self._uncaging_reader else image)
                    except TiffTruncatedError as err:  # cut during the replay: what was read stays
                        log.warning("%s", err)
                        self.truncated = {"promised": self.n_promised, "read": index}
                        return
                    where = f" ({lay.path.name} #{k})" if len(self._layouts) > 1 else ""
                    self._counter.see(index, image, where=where)
                    self._pacer.wait(index - self.start_index)
                    t = (
                        lay.plane_times_s[k]
                        if lay.plane_times_s and len(self._layouts) == 1
                        else index * self.interval_s
                    )
                    yield Frame(
                        index=index,
                        time_s=t - self.uncaging_time_s,
                        image=image,
                        wall_time=time.time(),
                        uncaging_signal=signal,
                    )
                    index += 1
            finally:
                self.close()
        if index < self.n_promised:
            self.truncated = {"promised": self.n_promised, "read": index}

    def close(self) -> None:
        """Release the open file (idempotent)."""
        for reader in (self._reader, self._uncaging_reader):
            if reader is not None:
                reader.close()
        self._reader = self._uncaging_reader = None
