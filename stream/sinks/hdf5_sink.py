"""``run.h5``: the archive of a run, written incrementally and readable while it runs (SWMR).

Layout (DESIGN §7; names are a contract, changed only with `HDF5_SCHEMA_VERSION`):

- ``/frames/index``, ``/frames/time_s``: one entry per analysed pair (i-1, i),
  keyed by the later frame ``i``.
- ``/frames/image`` (N x rows x cols, the raw frames, one chunk per frame,
  ``outputs.frames_compression``: lzf (default), gzip or none, with byte shuffle),
  ``/frames/image_index``, ``/frames/image_time_s``: when ``outputs.keep_frames``.
- ``/piv/x``, ``/piv/y`` (grid centres, px), ``/piv/u``, ``/piv/v`` (T x ny x nx,
  px per pair), ``/piv/valid`` (bool), ``/piv/quality``.
- ``/metrics/<name>`` (length T, float64, NaN where a pair has no value).
- ``/maps/<name>`` (T x ...), per-pair maps from `PairResult.maps`.
- ``/events``: table ``kind``, ``frame``, ``time_s``, ``confidence``, ``detail``
  (``kind`` up to 32 bytes, ``detail`` up to 256 bytes UTF-8, longer text is cut).
- ``/truth/u``, ``/truth/v`` (true displacement at the PIV grid, T x ny x nx),
  ``/truth/mean_areal_hencky``, ``/truth/detached``, ``/truth/hencky_window_cum``
  (lattice: 0.5 ln det of the window-averaged deformation gradient since the
  first frame, T x ny x nx on the reference PIV grid) and ``/truth/hencky_stencil_cum``
  (the same over the strain fit's square), ``/truth/<key>`` for any
  other scalar in the frames' truth; attribute ``detach_frame``
  (-1: none) and ``truth_meta`` (JSON). Only for simulated sources.
- Attributes on ``/``: ``scene``, ``versions`` (JSON), ``schema_version``,
  ``run_id``; at close ``run_stop`` (JSON) and ``sink_counts`` (JSON).

SWMR: every dataset a reader needs is created at the first result (the
frame datasets at the first frame), then SWMR mode starts and each write is
flushed, so a reader opening with ``swmr=True`` sees every finished pair. A
metric or map whose name first appears after SWMR started is kept in memory
and written at close (NaN-padded to length T): readers see it once the run
ends. Data problems (a map of another shape, a frame of another shape, a
changed PIV grid) are logged and counted in ``sink_counts``, never raised.

A run whose writer was killed leaves every flushed pair readable, but the file
is still flagged open for writing: open it with ``h5py.File(path, "r",
libver="latest", swmr=True)`` (as `readback.read_h5` does) or clear the flag
with ``h5clear -s run.h5``.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gelstream.analysis.events import Event
from gelstream.stream.frame import Frame
from gelstream.stream.results import PairResult
from gelstream.stream.scene import Scene
from gelstream.stream.sinks.base import claim_output, metric_value
from gelstream.stream.sinks.truth_grid import extra_truth_scalars, truth_on_grid

log = logging.getLogger(__name__)

HDF5_SCHEMA_VERSION = 1
KNOWN_METRICS = (
    "hencky_areal",
    "hencky_areal_cum",
    "hencky_paper",
    "hencky_paper_cum",
    "boundary_hencky_cum",
    "q_abs",
    "cos2theta",
    "kurtosis",
    "activity",
    "valid_fraction",
)
_COMPRESSION: dict[str, dict[str, Any]] = {
    "lzf": {"compression": "lzf", "shuffle": True},
    "gzip": {"compression": "gzip", "compression_opts": 1, "shuffle": True},
    "none": {},
}
EVENT_DTYPE = np.dtype(
    [("kind", "S32"), ("frame", "<i8"), ("time_s", "<f8"), ("confidence", "<f8"), ("detail", "S256")]
)


def _utf8(text: str, n: int) -> bytes:
    raw = text.encode("utf-8")
    return raw[:n].decode("utf-8", "ignore").encode("utf-8")


class Hdf5Sink:
    """Writes ``run.h5`` (see the module docstring for the layout).

    Parameters
    ----------
    path : Path
        The file to create.
    scene : Scene
        Stored as JSON; ``outputs.keep_frames`` decides ``/frames/image``.
    run_id : str
        Stored as an attribute.
    versions : dict[str, str]
        Package versions, stored as JSON.
    overwrite : bool
        Replace an existing file.
    has_truth : bool
        Create ``/truth`` (simulated sources).
    """

    def __init__(
        self, path: Path, scene: Scene, *, run_id: str, versions: dict[str, str], overwrite: bool, has_truth: bool
    ) -> None:
        self.path = claim_output(Path(path), overwrite=overwrite)
        self.keep_frames = scene.outputs.keep_frames
        self.frames_compression = scene.outputs.frames_compression
        self.has_truth = has_truth
        self.counts: dict[str, int] = {
            "frames": 0,
            "results": 0,
            "events": 0,
            "skipped_frames": 0,
            "skipped_maps": 0,
            "skipped_metrics": 0,
            "piv_grid_changes": 0,
            "late_metrics": 0,
        }
        self._truth_meta: dict[str, Any] = {}
        src = scene.source
        if src.kind == "synthetic" and src.motion == "pinned-detach" and src.detach_frame < src.n_frames:
            self._truth_meta["detach_frame"] = int(src.detach_frame)
        self._late: dict[str, dict[int, Any]] = {}
        self._grid: tuple[np.ndarray, np.ndarray] | None = None
        self._closed = False
        f = h5py.File(self.path, "w", libver="latest")
        self._f = f
        f.attrs["scene"] = scene.model_dump_json()
        f.attrs["versions"] = json.dumps(versions, sort_keys=True)
        f.attrs["schema_version"] = HDF5_SCHEMA_VERSION
        f.attrs["run_id"] = run_id
        for g in ("frames", "piv", "metrics", "maps"):
            f.create_group(g)
        self._ds: dict[str, h5py.Dataset] = {}  # open handles: looking names up costs more than writing
        self._pair: list[h5py.Dataset] = []  # datasets with one row per pair
        self._series("frames/index", (), "<i8", 0, 0)
        self._series("frames/time_s", (), "<f8", np.nan, 0)
        f.create_dataset("events", (0,), maxshape=(None,), chunks=(64,), dtype=EVENT_DTYPE)
        if has_truth:
            f.create_group("truth")
        f.flush()

    # -- helpers ------------------------------------------------------------------------
    @property
    def swmr(self) -> bool:
        """True once SWMR mode has started."""
        return bool(self._f.swmr_mode) if not self._closed else False

    def _start_swmr(self) -> None:
        if self._f.swmr_mode:
            return
        if self.keep_frames and "frames/image" not in self._f:
            return  # wait for the first frame so /frames/image exists before SWMR starts
        if "piv/u" not in self._ds:
            return
        self._f.swmr_mode = True
        log.debug("%s: SWMR mode on", self.path)

    def _d(self, key: str) -> h5py.Dataset:
        ds = self._ds.get(key)
        if ds is None:
            ds = self._ds[key] = self._f[key]
        return ds

    def _series(
        self, name: str, shape: tuple[int, ...], dtype: Any, fill: Any, length: int, *, compress: bool = False
    ) -> h5py.Dataset:
        """Create a per-pair dataset (rows grow with the pairs) and register its handle."""
        ds = self._ds[name] = self._f.create_dataset(
            name,
            (length, *shape),
            # an empty grid (frames smaller than one window) still needs positive chunk dimensions
            maxshape=(None, *(d if d else None for d in shape)),
            chunks=(1, *(max(d, 1) for d in shape)) if shape else (256,),
            dtype=dtype,
            fillvalue=fill,
            compression="lzf" if compress else None,
        )
        self._pair.append(ds)
        return ds

    @staticmethod
    def _map_kind(arr: np.ndarray) -> tuple[Any, Any]:
        if arr.dtype == np.bool_:
            return (np.bool_, False)
        if np.issubdtype(arr.dtype, np.integer):
            return (arr.dtype, 0)  # masks and labels stay integers (a uint8 mask is 4x smaller than float32)
        return (np.float32, np.nan)

    def _create_pair_datasets(self, r: PairResult) -> None:
        f, fld = self._f, r.field
        ny, nx = fld.shape
        f.create_dataset("piv/x", data=np.asarray(fld.x, np.float64))
        f.create_dataset("piv/y", data=np.asarray(fld.y, np.float64))
        for name in ("u", "v", "quality"):
            self._series(f"piv/{name}", (ny, nx), np.float32, np.nan, 0)
        self._series("piv/valid", (ny, nx), np.bool_, False, 0)
        for name in dict.fromkeys((*KNOWN_METRICS, *r.metrics)):
            self._series(f"metrics/{name}", (), np.float64, np.nan, 0)
        for name, arr in r.maps.items():
            arr = np.asarray(arr)
            self._series(f"maps/{name}", arr.shape, *self._map_kind(arr), 0, compress=arr.size >= 65536)
        if self.has_truth:
            for name in ("u", "v"):
                self._series(f"truth/{name}", (ny, nx), np.float32, np.nan, 0)
            for name in ("hencky_window_cum", "hencky_stencil_cum"):
                if name in r.truth:
                    self._series(f"truth/{name}", (ny, nx), np.float32, np.nan, 0)
            self._series("truth/mean_areal_hencky", (), np.float64, np.nan, 0)
            self._series("truth/detached", (), np.int8, -1, 0)
            for key in extra_truth_scalars(r.truth):
                self._series(f"truth/{key}", (), np.float64, np.nan, 0)
        self._grid = (np.asarray(fld.x), np.asarray(fld.y))

    # -- Sink API -----------------------------------------------------------------------
    def write_frame(self, frame: Frame) -> None:
        """Store the raw frame in ``/frames/image`` (when ``keep_frames``) and flush."""
        if self._closed or not self.keep_frames:
            return
        img = np.asarray(frame.image)
        f = self._f
        if "frames/image" not in f:
            if f.swmr_mode:
                self.counts["skipped_frames"] += 1
                return
            f.create_dataset(
                "frames/image",
                (0, *img.shape),
                maxshape=(None, *img.shape),
                chunks=(1, *img.shape),
                dtype=img.dtype,
                **_COMPRESSION[self.frames_compression],
            )
            f.create_dataset("frames/image_index", (0,), maxshape=(None,), chunks=(256,), dtype="<i8")
            f.create_dataset("frames/image_time_s", (0,), maxshape=(None,), chunks=(256,), dtype="<f8")
        ds = f["frames/image"]
        if img.shape != ds.shape[1:] or img.dtype != ds.dtype:
            self.counts["skipped_frames"] += 1
            log.warning(
                "%s: frame %d of %s %s not stored: /frames/image holds %s %s",
                self.path,
                frame.index,
                img.shape,
                img.dtype,
                ds.shape[1:],
                ds.dtype,
            )
            return
        n = ds.shape[0]
        for name in ("frames/image", "frames/image_index", "frames/image_time_s"):
            f[name].resize(n + 1, axis=0)
        ds[n] = img
        f["frames/image_index"][n] = frame.index
        f["frames/image_time_s"][n] = frame.time_s
        self.counts["frames"] += 1
        self._start_swmr()
        f.flush()

    def write_result(self, result: PairResult) -> None:
        """Append one pair: index, time, PIV field, metrics, maps, truth; flush."""
        if self._closed:
            return
        f, r = self._f, result
        if "piv/u" not in self._ds:
            self._create_pair_datasets(r)
        t = self._d("frames/index").shape[0]
        for ds in self._pair:
            ds.resize(t + 1, axis=0)
        self._d("frames/index")[t] = r.index
        self._d("frames/time_s")[t] = r.time_s
        fld = r.field
        gx, gy = self._grid if self._grid is not None else (self._d("piv/x")[()], self._d("piv/y")[()])
        same = fld.shape == self._d("piv/u").shape[1:] and np.allclose(fld.x, gx) and np.allclose(fld.y, gy)
        if same:
            self._d("piv/u")[t] = fld.u
            self._d("piv/v")[t] = fld.v
            self._d("piv/valid")[t] = fld.valid
            self._d("piv/quality")[t] = fld.quality
        else:
            self.counts["piv_grid_changes"] += 1
            log.warning(
                "%s: pair %d has PIV grid %s, the file holds %s: stored as NaN",
                self.path,
                r.index,
                fld.shape,
                self._d("piv/u").shape[1:],
            )
        for name, raw in r.metrics.items():
            key = f"metrics/{name}"
            try:
                value = metric_value(raw)
            except TypeError:
                self.counts["skipped_metrics"] += 1
                log.warning("%s: metric %s of pair %d is %r, not a number: not stored", self.path, name, r.index, raw)
                continue
            if key in self._ds:
                self._ds[key][t] = value
            elif not f.swmr_mode:
                self._series(key, (), np.float64, np.nan, t + 1)[t] = value
            else:
                self._late_value(key, t, value)
        for name, arr in r.maps.items():
            self._write_map(name, np.asarray(arr), t, r.index)
        if self.has_truth and r.truth:
            self._write_truth(r, t)
        self.counts["results"] += 1
        self._start_swmr()
        f.flush()

    def _late_value(self, key: str, t: int, value: Any) -> None:
        if key not in self._late:
            self.counts["late_metrics"] += 1
            log.info("%s: %s first appears at row %d after SWMR start: written at close", self.path, key, t)
        self._late.setdefault(key, {})[t] = value

    def _write_map(self, name: str, arr: np.ndarray, t: int, index: int) -> None:
        f, key = self._f, f"maps/{name}"
        if key not in self._ds:
            if f.swmr_mode:
                self._late_value(key, t, arr.copy())
                return
            self._series(key, arr.shape, *self._map_kind(arr), t + 1)
        ds = self._ds[key]
        if arr.shape != ds.shape[1:]:
            self.counts["skipped_maps"] += 1
            log.warning(
                "%s: map %s of pair %d has shape %s, expected %s: not stored",
                self.path,
                name,
                index,
                arr.shape,
                ds.shape[1:],
            )
            return
        ds[t] = arr

    def _write_truth(self, r: PairResult, t: int) -> None:
        truth = r.truth
        if "u_px" in truth and "v_px" in truth:
            self._d("truth/u")[t] = truth_on_grid(truth, "u_px", r.field.x, r.field.y)
            self._d("truth/v")[t] = truth_on_grid(truth, "v_px", r.field.x, r.field.y)
        for name in ("hencky_window_cum", "hencky_stencil_cum"):
            if name in truth and f"truth/{name}" in self._ds:
                self._d(f"truth/{name}")[t] = truth_on_grid(
                    truth, name, r.field.x, r.field.y, coords=("window_x_px", "window_y_px")
                )
        if "mean_areal_hencky" in truth:
            self._d("truth/mean_areal_hencky")[t] = float(truth["mean_areal_hencky"])
        if "detached" in truth:
            self._d("truth/detached")[t] = int(bool(truth["detached"]))
        if truth.get("detach_frame") is not None:
            self._truth_meta.setdefault("detach_frame", int(truth["detach_frame"]))
        for key, value in extra_truth_scalars(truth).items():
            name = f"truth/{key}"
            if name in self._ds:
                self._ds[name][t] = value
            elif not self._f.swmr_mode:
                self._series(name, (), np.float64, np.nan, t + 1)[t] = value
            else:
                self._late_value(name, t, value)

    def write_event(self, event: Event) -> None:
        """Append one row to ``/events``; flush."""
        if self._closed:
            return
        ds = self._f["events"]
        n = ds.shape[0]
        ds.resize(n + 1, axis=0)
        row = np.zeros((), EVENT_DTYPE)
        row["kind"], row["frame"], row["time_s"] = _utf8(event.kind, 32), event.frame, event.time_s
        row["confidence"], row["detail"] = event.confidence, _utf8(event.detail, 256)
        ds[n] = row
        self.counts["events"] += 1
        self._f.flush()

    def close(self, run_stop: dict[str, Any]) -> None:
        """Write late metrics and maps, ``run_stop`` and counts, then close (idempotent)."""
        if self._closed:
            return
        self._closed = True
        f = self._f
        try:
            t = self._d("frames/index").shape[0]
            for key, rows in self._late.items():  # the run is over: readers see these after reopening
                first = next(iter(rows.values()))
                shape = np.shape(first)
                dtype, fill = self._map_kind(np.asarray(first)) if shape else (np.float64, np.nan)
                ds = self._series(key, shape, dtype, fill, t)
                for row, value in rows.items():
                    ds[row] = value
            meta = {**self._truth_meta, **dict(run_stop.get("truth_meta") or {})}
            if meta.get("detach_frame") is None and meta.get("detach_time_s") is not None and t:
                # a lattice source knows when its gel let go, not at which frame: the first frame at or after it
                times = self._d("frames/time_s")[:t]
                later = np.flatnonzero(times >= float(meta["detach_time_s"]))
                if len(later):
                    meta["detach_frame"] = int(self._d("frames/index")[int(later[0])])
            if self.has_truth:
                f["truth"].attrs["detach_frame"] = (
                    int(meta["detach_frame"]) if meta.get("detach_frame") is not None else -1
                )
                f["truth"].attrs["truth_meta"] = json.dumps(meta, default=str)
            f.attrs["run_stop"] = json.dumps(run_stop, default=str)
            f.attrs["sink_counts"] = json.dumps(self.counts)
            f.flush()
        finally:
            f.close()
