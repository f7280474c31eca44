"""How the frames of one TIFF file are laid out: series, axes, time axis, interval.

`inspect_tiff_file` reads only the header and IFDs of a file and returns a
`TiffLayout` that knows how to read frame ``k`` alone (memory-mapped when the
data are contiguous and uncompressed, page by page otherwise).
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
    path: Path, *, time_axis: str | None = None, channel: int | None = None, z_index: int | None = None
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

    Raises
    ------
    InputError
        Missing, unreadable or truncated file; mixed page shapes; RGB or an
        unsupported dtype; ambiguous axes (naming the option that resolves it).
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
        if "S" in axes:
            check_mono_shape(shape[-3:] if axes.endswith("S") else shape, origin=str(path), axes="YXS")
            raise InputError(f"{path}: frames have colour samples (axes {axes}): save a mono (grayscale) image")
        dtype = check_dtype(series.dtype, origin=str(path))
        if not axes.endswith("YX"):
            raise InputError(f"{path}: series axes {axes} do not end in YX: re-export with rows and columns last")
        frame_shape = check_mono_shape(shape[-2:], origin=str(path))
        t_pos, fixed = _choose_axes(path, axes, shape[:-2], time_axis=time_axis, channel=channel, z_index=z_index)
        n_frames = shape[t_pos] if t_pos is not None else 1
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
        if contiguous:
            need = offset + int(np.prod(shape)) * dtype.itemsize
            if need > size:
                raise InputError(
                    f"{path}: truncated TIFF: its {n_frames} frames need {need} bytes, the file has {size}"
                )
        else:
            pages = [s.pages[0] for s in tif.series] if per_series else series.pages
            expected = int(np.prod(shape[:-2])) if len(shape) > 2 else 1
            if len(pages) < expected or any(p is None for p in pages):
                raise InputError(f"{path}: truncated TIFF: {len(pages)} of {expected} pages are readable")
            last = pages[-1]
            ends = [o + c for o, c in zip(last.dataoffsets, last.databytecounts, strict=True)]
            if ends and max(ends) > size:
                raise InputError(f"{path}: truncated TIFF: the last page ends at byte {max(ends)}, file has {size}")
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
    )


class TiffFrameReader:
    """Reads time point ``k`` of one file alone; memory-mapped when contiguous.

    Use as a context manager, or call `close`.
    """

    def __init__(self, layout: TiffLayout) -> None:
        self.layout = layout
        self._mm: np.ndarray | None = None
        self._tif: tifffile.TiffFile | None = None
        if layout.contiguous:
            try:
                self._mm = tifffile.memmap(layout.path, series=layout.series_index, mode="r")
            except Exception:  # e.g. byte order the memmap cannot express; read pages instead
                self._mm = None
        if self._mm is None:
            self._tif = _open(layout.path)

    def read(self, k: int) -> np.ndarray:
        """Return frame ``k`` as a 2-D array (a read-only view when memory-mapped)."""
        lay = self.layout
        if not 0 <= k < lay.n_frames:
            raise IndexError(f"{lay.path}: frame {k} out of range 0..{lay.n_frames - 1}")
        lead = lay.leading_index(k)
        if self._mm is not None:
            view = self._mm[lead] if lead else self._mm
            # a big-endian file maps as '>u2': hand out native order, as a page read would
            return view if view.dtype.isnative else view.astype(view.dtype.newbyteorder("="))
        if self._tif is None:
            raise InputError(f"{lay.path}: reader is closed")
        page_no = int(np.ravel_multi_index(lead, lay.series_shape[:-2])) if lead else 0
        try:
            if lay.series_index < 0:
                data = self._tif.series[page_no].pages[0].asarray()
            else:
                data = self._tif.series[lay.series_index].pages[page_no].asarray()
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
        self._mm = None

    def __enter__(self) -> TiffFrameReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
