"""How the frames of one TIFF file are laid out: series, axes, time axis, interval.

`inspect_tiff_file` reads only the header and IFDs of a file and returns a
`TiffLayout` that knows how to read frame ``k`` alone (one positioned read when
the data are contiguous and uncompressed, page by page otherwise).

A truncated or damaged file is not an error as long as one frame is readable:
the layout counts the frames its metadata promise (ImageJ ``images``/``frames``,
tifffile's shaped description, the series) and those whose bytes are in the
file, and the reader raises `TiffTruncatedError` where the data end, also when
the file shrinks during a replay (reads are plain reads, never a memory map
that would die of SIGBUS). A declared frame larger than ``max_frame_px``
squared is refused before anything is allocated.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tifffile

from gelstream.acquisition.checks import check_dtype, check_mono_shape
from gelstream.errors import InputError

MAX_FRAME_PX = 16384
"""Default bound on a frame's side: frames of more than MAX_FRAME_PX**2 pixels are refused unread."""


class TiffTruncatedError(InputError):
    """The file's data end before the frame asked for (truncated, or shrunk during the replay)."""

_TIME_UNITS_S = {
    "s": 1.0,
    "sec": 1.0,
    "second": 1.0,
    "seconds": 1.0,
    "ms": 1e-3,
    "msec": 1e-3,
    "millisecond": 1e-3,
    "milliseconds": 1e-3,
    "us": 1e-6,
    "µs": 1e-6,
    "microsecond": 1e-6,
    "min": 60.0,
    "minute": 60.0,
    "minutes": 60.0,
    "h": 3600.0,
    "hr": 3600.0,
    "hour": 3600.0,
    "hours": 3600.0,
}
_GENERIC_AXES = "IQ"  # tifffile's names for "pages" when a file says nothing about them


@dataclass
class TiffLayout:
    """Where the frames of one TIFF file are and how to read one.

    Attributes
    ----------
    path : Path
        The file.
    shape : tuple[int, int]
        Frame shape (rows, cols).
    dtype : numpy.dtype
        Pixel dtype.
    n_frames : int
        Number of time points.
    interval_s : float or None
        Frame interval from the metadata (ImageJ ``finterval``, OME
        ``TimeIncrement`` or ``DeltaT``), None if the file does not say.
    axes : str
        The series' axes as tifffile names them (e.g. ``'TCYX'``).
    contiguous : bool
        True when the frames are memory-mapped, False when read page by page.
    plane_times_s : tuple of float or None
        Acquisition time of each frame since the first (OME ``DeltaT``, when
        every frame has one and they increase), else None.
    """

    path: Path
    shape: tuple[int, int]
    dtype: np.dtype
    n_frames: int
    interval_s: float | None
    axes: str
    contiguous: bool
    series_index: int  # -1: one 2-D series per frame
    series_shape: tuple[int, ...]
    time_pos: int | None  # position of the time axis among the leading (non-YX) axes
    fixed: dict[int, int]  # leading-axis position -> selected index (channel, z)
    plane_times_s: tuple[float, ...] | None = None  # OME DeltaT of each frame since the first, s
    n_promised: int = 0  # time points the metadata declare (n_frames: those whose data are in the file)
    data_offset: int | None = None  # byte offset of plane 0 of contiguous data
    file_dtype: np.dtype | None = None  # dtype with the file's byte order
    use_file_pages: bool = False  # pages are the file's IFDs (the declared series had to be rebuilt)

    def page_number(self, k: int) -> int:
        """Flat plane (page) number of time point ``k``."""
        lead = self.leading_index(k)
        return int(np.ravel_multi_index(lead, self.series_shape[:-2])) if lead else 0

    def leading_index(self, k: int) -> tuple[int, ...]:
        """Index tuple over the leading (non-YX) axes of time point ``k``."""
        lead = self.series_shape[:-2]
        idx = [self.fixed.get(p, 0) for p in range(len(lead))]
        if self.time_pos is not None:
            idx[self.time_pos] = k
        return tuple(idx)


def _open(path: Path) -> tifffile.TiffFile:
    if not path.exists():
        raise InputError(f"{path}: file does not exist: check the path")
    try:
        return tifffile.TiffFile(path)
    except PermissionError:
        raise InputError(f"{path}: file cannot be read (permission denied): fix its permissions") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a TIFF file") from None
    except Exception as err:  # tifffile raises TiffFileError, struct.error, ValueError, OSError
        raise InputError(f"{path}: not a readable TIFF ({type(err).__name__}: {err}): re-export the file") from None


def _imagej_interval(tif: tifffile.TiffFile) -> float | None:
    meta = tif.imagej_metadata or {}
    fint = meta.get("finterval")
    if fint is None:
        return None
    unit = str(meta.get("tunit", "sec")).strip().lower()
    scale = _TIME_UNITS_S.get(unit)
    value = float(fint) * scale if scale is not None else float("nan")
    return value if math.isfinite(value) and value > 0 else None


def _ome_times(tif: tifffile.TiffFile) -> tuple[float | None, dict[int, float]]:
    """OME frame interval (``TimeIncrement``, else the median ``DeltaT`` step) and per-T ``DeltaT`` in s."""
    xml = tif.ome_metadata
    if not xml:
        return None, {}
    try:
        root = ET.fromstring(xml)
    except ET.ParseError:
        return None, {}
    pixels = [el for el in root.iter() if el.tag.endswith("}Pixels") or el.tag == "Pixels"]
    if not pixels:
        return None, {}
    px = pixels[0]
    times: dict[int, float] = {}
    for plane in px:
        if plane.tag.endswith("Plane") and plane.get("DeltaT") is not None:
            scale = _TIME_UNITS_S.get(plane.get("DeltaTUnit", "s").strip().lower(), float("nan"))
            value = float(plane.get("DeltaT")) * scale
            if math.isfinite(value):
                times.setdefault(int(plane.get("TheT", 0)), value)
    inc = px.get("TimeIncrement")
    if inc is not None:
        scale = _TIME_UNITS_S.get(px.get("TimeIncrementUnit", "s").strip().lower())
        if scale is not None and float(inc) > 0:
            return float(inc) * scale, times
    if len(times) >= 2:
        ts = np.array([times[k] for k in sorted(times)])
        step = float(np.median(np.diff(ts)) / np.median(np.diff(sorted(times))))
        return (step if math.isfinite(step) and step > 0 else None), times
    return None, times


def _declared_series(tif: tifffile.TiffFile, axes: str, shape: tuple[int, ...]) -> tuple[str, tuple[int, ...], bool]:
    """The series as the metadata declare it, and whether tifffile had to collapse it (a truncated file)."""
    planes = math.prod(shape[:-2])
    ij = tif.imagej_metadata if tif.is_imagej else None
    if ij:
        sizes = [(a, int(ij.get(key, 1) or 1)) for a, key in (("T", "frames"), ("Z", "slices"), ("C", "channels"))]
        images = int(ij.get("images", 1) or 1)
        if math.prod(n for _, n in sizes) == images and images > planes:
            lead = [(a, n) for a, n in sizes if n > 1]
            return "".join(a for a, _ in lead) + axes[-2:], (*(n for _, n in lead), *shape[-2:]), True
    shaped = tif.shaped_metadata if tif.is_shaped else None
    if shaped and "shape" in shaped[0]:
        dshape = tuple(int(v) for v in shaped[0]["shape"])
        if len(dshape) >= 2 and dshape[-2:] == tuple(shape[-2:]) and math.prod(dshape[:-2]) > planes:
            daxes = shaped[0].get("axes") or "Q" * (len(dshape) - 2) + "YX"
            if len(daxes) == len(dshape):
                return daxes, dshape, True
    return axes, shape, False


def _readable_frames(lay_lead: tuple[int, ...], t_pos: int | None, base: int, n: int, available: int) -> int:
    """How many time points ``k = 0..n-1`` have their plane (``base + k * stride``) among ``available``."""
    if t_pos is None:
        return 1 if base < available else 0
    stride = math.prod(lay_lead[t_pos + 1:])
    if available <= base:
        return 0
    return min(n, (available - base - 1) // stride + 1)


def _choose_axes(
    path: Path,
    axes: str,
    lead_shape: tuple[int, ...],
    *,
    time_axis: str | None,
    channel: int | None,
    z_index: int | None,
) -> tuple[int | None, dict[int, int]]:
    lead_axes = axes[: len(lead_shape)]
    sizes = dict(zip(lead_axes, lead_shape, strict=True))
    if time_axis is not None:
        if time_axis not in lead_axes:
            raise InputError(
                f"{path}: source.time_axis={time_axis!r} is not an axis of this file (axes {axes}, "
                f"shape {(*lead_shape, 'Y', 'X')}): choose one of {list(lead_axes) or 'none (single frame)'}"
            )
        t_ax: str | None = time_axis
    elif "T" in lead_axes:
        t_ax = "T"
    else:
        picked = {"C": channel, "Z": z_index}  # a channel or slice chosen is no time axis (a CYX file per frame)
        big = [a for a in lead_axes if sizes[a] > 1 and picked.get(a) is None]
        if not big:
            t_ax = None
        elif len(big) == 1 and big[0] in _GENERIC_AXES:
            t_ax = big[0]
        elif len(big) == 1 and big[0] in ("C", "Z"):  # one frame of several channels (or slices)
            key = "channel" if big[0] == "C" else "z_index"
            raise InputError(
                f"{path}: axes {axes} have {big[0]}={sizes[big[0]]} and no time axis: set source.{key} "
                f"(0..{sizes[big[0]] - 1}) to pick one (or source.time_axis = {big[0]!r} if it holds the time points)"
            )
        else:
            desc = ", ".join(f"{a}={sizes[a]}" for a in big)
            raise InputError(
                f"{path}: axes {axes} ({desc}) have no time axis T: set source.time_axis to the axis that "
                f"holds the time points (e.g. time_axis = {big[0]!r}) or re-save the stack as frames"
            )
    t_pos = lead_axes.index(t_ax) if t_ax is not None else None
    fixed: dict[int, int] = {}
    for pos, a in enumerate(lead_axes):
        if a == t_ax:
            continue
        size = sizes[a]
        want = channel if a == "C" else z_index if a == "Z" else None
        key = "channel" if a == "C" else "z_index" if a == "Z" else None
        if want is not None:
            if not 0 <= want < size:
                raise InputError(f"{path}: source.{key}={want} is out of range for {a}={size}: give 0..{size - 1}")
            fixed[pos] = want
        elif size > 1:
            fix = f"set source.{key} (0..{size - 1})" if key else f"export a single {a} plane"
            raise InputError(f"{path}: axes {axes} have {a}={size} besides time {t_ax}: {fix} to pick one")
    return t_pos, fixed


def inspect_tiff_file(
    path: Path, *, time_axis: str | None = None, channel: int | None = None, z_index: int | None = None,
    max_frame_px: int = MAX_FRAME_PX,
) -> TiffLayout:
    """Read the layout of one TIFF file without loading its pixels.

    Parameters
    ----------
    path : Path
        A TIFF file (multi-page, ImageJ hyperstack or OME-TIFF).
    time_axis : str, optional
        Axis letter holding the time points (default: ``T``, or the only
        page axis of a plain multi-page file).
    channel, z_index : int, optional
        Plane to take along ``C`` / ``Z`` when the file has several.
    max_frame_px : int
        Frames of more than ``max_frame_px**2`` pixels are refused before any pixel is read.

    Raises
    ------
    InputError
        Missing or unreadable file, or a truncated one with no readable frame; a frame beyond
        ``max_frame_px``; mixed page shapes; RGB or an unsupported dtype; ambiguous axes (naming
        the option that resolves it).
    """
    path = Path(path)
    with _open(path) as tif:
        if not tif.series:
            raise InputError(f"{path}: TIFF holds no image data")
        shapes = [tuple(s.shape) for s in tif.series]
        if len(set(shapes)) > 1:
            raise InputError(
                f"{path}: pages have mixed shapes {sorted(set(shapes))}: all frames must have one shape "
                "(re-export the stack, or split it into one file per shape)"
            )
        dtypes = {str(s.dtype) for s in tif.series}
        if len(dtypes) > 1:
            raise InputError(f"{path}: pages have mixed dtypes {sorted(dtypes)}: all frames must have one dtype")
        per_series = len(tif.series) > 1
        if per_series and not all(s.axes == "YX" and s.dtype == tif.series[0].dtype for s in tif.series):
            raise InputError(
                f"{path}: file holds {len(tif.series)} image series (e.g. positions): export one series per file"
            )
        series = tif.series[0]
        axes, shape = series.axes, tuple(series.shape)
        if per_series:  # one 2-D series per frame, as a page-by-page writer leaves it
            axes, shape = "I" + axes, (len(tif.series), *shape)
        if len(shape) >= 2 and shape[-1] * shape[-2] > max_frame_px**2:
            raise InputError(
                f"{path}: frames of {shape[-1]} x {shape[-2]} px exceed source.max_frame_px={max_frame_px} "
                f"squared: refused unread (raise source.max_frame_px if such frames are real)"
            )
        rebuilt = False
        if not per_series:
            axes, shape, rebuilt = _declared_series(tif, axes, shape)
        if "S" in axes:
            if axes.endswith("S"):
                check_mono_shape(shape[-3:], origin=str(path), axes="YXS")
            else:  # planar samples: tifffile writes a (3 or 4, rows, cols) array so unless told otherwise
                n = shape[axes.index("S")]
                raise InputError(
                    f"{path}: the file holds {n} planar colour samples per page (axes {axes}, shape {shape}), not "
                    f"{n} mono frames. If they are frames, save them again with tifffile.imwrite(path, stack, "
                    "photometric='minisblack'); if it is a colour image, save one channel as grayscale"
                )
            raise InputError(f"{path}: frames have colour samples (axes {axes}): save a mono (grayscale) image")
        dtype = check_dtype(series.dtype, origin=str(path))
        if not axes.endswith("YX"):
            raise InputError(f"{path}: series axes {axes} do not end in YX: re-export with rows and columns last")
        frame_shape = check_mono_shape(shape[-2:], origin=str(path))
        t_pos, fixed = _choose_axes(path, axes, shape[:-2], time_axis=time_axis, channel=channel, z_index=z_index)
        n_promised = shape[t_pos] if t_pos is not None else 1
        n_frames = n_promised
        interval = _imagej_interval(tif) if tif.is_imagej else None
        plane_times: tuple[float, ...] | None = None
        if tif.is_ome:
            ome_interval, times = _ome_times(tif)
            interval = interval if interval is not None else ome_interval
            t_ax = axes[t_pos] if t_pos is not None else None
            if t_ax == "T" and all(k in times for k in range(n_frames)) and n_frames > 1:
                ts = np.array([times[k] for k in range(n_frames)])
                if np.all(np.diff(ts) > 0):
                    plane_times = tuple(float(t - ts[0]) for t in ts)
        size = path.stat().st_size
        offset = None if per_series else series.dataoffset
        contiguous = offset is not None
        lead_shape = tuple(shape[:-2])
        fixed_lead = [fixed.get(p, 0) for p in range(len(lead_shape))]
        base = int(np.ravel_multi_index(tuple(fixed_lead), lead_shape)) if lead_shape else 0
        plane_bytes = math.prod(frame_shape) * dtype.itemsize
        if contiguous:
            available = max(0, size - offset) // plane_bytes
        else:
            pages = [s.pages[0] for s in tif.series] if per_series else (tif.pages if rebuilt else series.pages)
            available = 0
            for page in pages:  # the leading pages whose data are all in the file
                if page is None or not hasattr(page, "dataoffsets"):
                    break
                ends = [o + c for o, c in zip(page.dataoffsets, page.databytecounts, strict=True)]
                if not ends or max(ends) > size:
                    break
                available += 1
        n_frames = _readable_frames(lead_shape, t_pos, base, n_promised, available)
        if n_frames == 0:
            raise InputError(f"{path}: truncated TIFF: none of its {n_promised} frame(s) is in the file ({size} "
                             "bytes): re-export or copy the file again")
    return TiffLayout(
        path=path,
        shape=frame_shape,
        dtype=dtype,
        n_frames=int(n_frames),
        interval_s=interval,
        axes=axes,
        contiguous=contiguous,
        series_index=-1 if per_series else 0,
        series_shape=shape,
        time_pos=t_pos,
        fixed=fixed,
        plane_times_s=plane_times,
        n_promised=int(n_promised),
        data_offset=offset,
        file_dtype=dtype.newbyteorder(tif.byteorder),
        use_file_pages=rebuilt and not contiguous,
    )


class TiffFrameReader:
    """Reads time point ``k`` of one file alone: one positioned read when contiguous, else its page.

    Reads are plain reads into a fresh array (no memory map), so a file that shrinks during the
    replay gives a `TiffTruncatedError`, never a SIGBUS. Use as a context manager, or call `close`.
    """

    def __init__(self, layout: TiffLayout) -> None:
        self.layout = layout
        self._fh = None
        self._tif: tifffile.TiffFile | None = None
        if layout.contiguous and layout.data_offset is not None:
            try:
                self._fh = open(layout.path, "rb", buffering=0)
            except OSError as err:
                raise InputError(f"{layout.path}: cannot be opened ({err.strerror})") from None
        else:
            self._tif = _open(layout.path)

    def read(self, k: int) -> np.ndarray:
        """Return frame ``k`` as a 2-D array in native byte order.

        Raises
        ------
        TiffTruncatedError
            The file holds no complete data for frame ``k`` (any more).
        InputError
            The reader is closed, or a page cannot be decoded although its bytes are there.
        """
        lay = self.layout
        if not 0 <= k < lay.n_promised:
            raise IndexError(f"{lay.path}: frame {k} out of range 0..{lay.n_promised - 1}")
        page_no = lay.page_number(k)
        if self._fh is not None:
            dtype = lay.file_dtype if lay.file_dtype is not None else lay.dtype
            out = np.empty(lay.shape, dtype=dtype)
            want = out.nbytes
            self._fh.seek(lay.data_offset + page_no * want)
            got = self._fh.readinto(memoryview(out).cast("B"))
            if got != want:
                raise TiffTruncatedError(f"{lay.path}: the data end inside frame {k} (plane {page_no}): the file is "
                                         "truncated or was cut during the replay")
            return out if out.dtype.isnative else out.astype(out.dtype.newbyteorder("="))
        if self._tif is None:
            raise InputError(f"{lay.path}: reader is closed")
        try:
            if lay.series_index < 0:
                page = self._tif.series[page_no].pages[0]
            elif lay.use_file_pages:
                page = self._tif.pages[page_no]
            else:
                page = self._tif.series[lay.series_index].pages[page_no]
        except (IndexError, KeyError):
            page = None
        if page is None:
            raise TiffTruncatedError(f"{lay.path}: frame {k} (page {page_no}) is not in the file: truncated")
        size = lay.path.stat().st_size
        ends = [o + c for o, c in zip(page.dataoffsets, page.databytecounts, strict=True)]
        if ends and max(ends) > size:
            raise TiffTruncatedError(f"{lay.path}: frame {k} (page {page_no}) ends past the file's end: truncated")
        try:
            data = page.asarray()
        except Exception as err:
            raise InputError(
                f"{lay.path}: frame {k} (page {page_no}) cannot be decoded ({err}): file damaged?"
            ) from None
        return data.reshape(lay.shape)

    def close(self) -> None:
        """Release the file (idempotent)."""
        if self._tif is not None:
            self._tif.close()
            self._tif = None
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> TiffFrameReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
