"""``run.h5``: the archive of a run, written incrementally and readable while it runs (SWMR).

Layout (DESIGN §7; names are a contract, changed only with `HDF5_SCHEMA_VERSION`):

- ``/frames/index``, ``/frames/time_s``: one entry per analysed pair (i-1, i),
  keyed by the later frame ``i``.
- ``/frames/image`` (N x rows x cols, the raw frames, one chunk per frame,
  ``outputs.frames_compression``: gzip level 1 (default), lzf or none, with byte shuffle),
  ``/frames/image_index``, ``/frames/image_time_s``: when ``outputs.keep_frames``.
- ``/frames/uncaging_signal``, ``/frames/uncaging_signal_index``: one entry per frame received, the
  robust mean of the uncaging channel (of the analysed image when there is none), and the frame index.
- ``/piv/x``, ``/piv/y`` (grid centres, px), ``/piv/u``, ``/piv/v`` (T x ny x nx,
  px per pair), ``/piv/valid`` (bool), ``/piv/quality``.
- ``/metrics/<name>`` (length T, float64, NaN where a pair has no value).
- ``/maps/<name>`` (T x ...), per-pair maps from `PairResult.maps`.
- ``/events``: table ``kind``, ``frame`` (when it happened), ``emitted_frame`` (the frame at
  whose arrival it was emitted live; -1 unknown), ``time_s``, ``confidence``, ``detail``
  (``kind`` up to 32 bytes, ``detail`` up to 256 bytes UTF-8, longer text is cut).
- ``/truth/u``, ``/truth/v`` (true displacement at the PIV grid, T x ny x nx),
  ``/truth/mean_areal_hencky``, ``/truth/detached``, ``/truth/hencky_window_cum``
  (lattice: 0.5 ln det of the window-averaged deformation gradient since the
  first frame, T x ny x nx on the reference PIV grid) and ``/truth/hencky_stencil_cum``
  (the same over the strain fit's square), ``/truth/<key>`` for any
  other scalar in the frames' truth; attributes ``detach_frame``
  (-1: none), ``detach_frame_edge`` (lattice: the first frame at which the gel's
  edge is visibly off a wall, ``/truth/wall_gap_px`` >= 6 px; -1: none),
  ``detach_frame_outline`` (the same on the outline's rows, ``/truth/wall_gap_outline_px``) and
  ``truth_meta`` (JSON). Only for simulated sources.
- ``/offline/<name>``: whole-run arrays written at close: ``correlation_matrix``
  (n x n, the strain fields' C_ij over the history, oldest first),
  ``correlation_frames``, ``kurtosis_offline`` (per full row), ``correlation_mask``.
- Attributes on ``/``: ``scene``, ``versions`` (JSON), ``schema_version``,
  ``run_id``, ``pixel_size_um``, ``interval_s``, ``uncaging_time_s``,
  ``uncaging_time_from``, ``piv_settings`` (JSON), ``hdf5_library``, ``git_commit`` (when the
  package runs from a git checkout); at close ``run_stop`` (JSON),
  ``sink_counts`` (JSON) and ``piv_settings_used`` (JSON, the first pair's).

Every dataset has ``units`` and ``description`` attributes from the one
outputs table (`gelstream.stream.sinks.outputs_table`); axis 0 of every
per-pair dataset has ``/frames/time_s`` as its dimension scale, the grid axes
``/piv/y`` and ``/piv/x``. The file is written with libver ``("v110", "v110")``
so that the HDF5 1.10 tools (h5ls, h5dump) read it.

SWMR: the file enters SWMR mode as soon as it is created (with the frame and
metric series of the outputs table already there), so a reader can open it at
any moment (`readback.open_live`). The datasets whose shape comes with the
first pair (PIV grid, maps, truth) are created then: a reader that opened
earlier sees them after reopening. A metric or map whose name first appears
after the first pair is kept in memory and written at close (NaN-padded to
length T). Data problems (a map of another shape, a frame of another shape, a
changed PIV grid) are logged and counted in ``sink_counts``, never raised.

Pair rows are written in blocks (``block_rows`` pairs, or every ``block_s`` seconds, whichever comes
first; the pipeline's sink: `BLOCK_ROWS`, `BLOCK_S`): one resize and one write per dataset per block
instead of ~50 small writes per pair. `flush` writes a block that is due, `write_rows` (and
`write_offline`, `close`) all that wait; ``/frames/index`` still grows
last, so a SWMR reader sees whole rows, at most ``block_s`` late. With ``block_rows=1`` (the default)
every pair is written and flushed in its `write_result`.

A run whose writer was killed leaves every flushed pair readable (the pairs of a block not yet written are
lost with it, as a pair being written was before: a resume analyses them again), but the file
is still flagged open for writing: open it with `readback.open_live` (SWMR
read, as `readback.read_h5` does) or clear the flag with ``h5clear -s run.h5``.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gelstream.analysis.events import Event
from gelstream.errors import bad_value
from gelstream.stream.frame import Frame
from gelstream.stream.results import PairResult
from gelstream.stream.scene import Scene
from gelstream.stream.sinks.base import claim_output, metric_value
from gelstream.stream.sinks.frame_chunk import deflated_chunk, direct_writable, write_chunk
from gelstream.stream.sinks.outputs_table import OUTPUTS, attributes
from gelstream.stream.sinks.provenance import prefetched_git_commit
from gelstream.stream.sinks.truth_grid import extra_truth_scalars, truth_on_grid

log = logging.getLogger(__name__)

HDF5_SCHEMA_VERSION = 4
"""4 (from 3): ``/events`` may hold the kind ``partial_slip`` (a wall slip that stopped while the gel held; only
when the scene lists it). 3 (from 2): per-pair /piv/predictor_used, predictor_rejected, seed_used, seed_rejected."""

PIV_DEVIATIONS = ("predictor_used", "predictor_rejected", "seed_used", "seed_rejected")
"""Per-pair flags of what the PIV of that pair did beyond the run's settings (`piv_deviations`)."""


def piv_deviations(settings: dict[str, Any]) -> dict[str, bool]:
    """The `PIV_DEVIATIONS` of one pair from its field's settings (`gelstream.analysis.piv.piv`)."""
    seeded = bool(settings.get("seeded_by")) and not settings.get("seed_rejected", False)
    return {"predictor_used": bool(settings.get("predictor_used", False)),
            "predictor_rejected": bool(settings.get("predictor_rejected", False)),
            "seed_used": seeded, "seed_rejected": bool(settings.get("seed_rejected", False))}
"""2 (one bump for the day's changes): ``cos2theta`` and ``q_abs`` are the paper's (C(t) and |<exp(i 2 theta)>|,
theta = 2 theta_p - <2 theta_p>), ``nematic_order`` (+ ``_weighted``, ``_noise_floor``), ``linear_contractility``,
``piv_noise_px``, ``anisotropy_floor``, ``n_directed`` are new, ``q_abs_weighted`` is gone, ``kurtosis`` is on the
accumulated field over the gel with a noise guard, ``/offline`` is new, ``/events`` gains ``emitted_frame``;
libver v110, gzip frames, ``units``/``description`` attributes, dimension scales, root attributes of the
scene's physics, SWMR from creation."""
LIBVER = ("v110", "v110")
CHUNK_CACHE: dict[str, Any] = {"rdcc_nbytes": 1 << 20, "rdcc_nslots": 11, "rdcc_w0": 1.0}
"""The writer's chunk cache per dataset: at most 11 chunks and 1 MiB, fully written chunks evicted first.

The sink writes every chunk once and reads nothing back, so the cache only has to hold the chunk being
filled (a 256-row chunk of a scalar series). HDF5 2.0's default (8 MiB and 8191 slots per dataset) keeps
every chunk written until 8191 of them are there: with one chunk per pair in ~15 grid datasets, run.h5's
writer grew by ~15 KiB per pair, linearly over the first 8 000 pairs (the soak's memory growth,
docs/soak.md). Bounded by slots, this cache is full after 11 pairs."""
BLOCK_ROWS = 4
"""Pairs per block write in a pipeline's run.h5 (`stream.sinks.open_sinks`) ..."""
HOLD_MAX_ROWS = 256
"""Rows `Hdf5Sink.hold_rows` may keep back at most (then they are written anyway)."""
BLOCK_S = 0.25
"""... or at most this many seconds after the oldest pair waiting (a live reader sees rows at most this late;
at 512² and max pacing the 4 pairs come first)."""
_MISSING = object()
TIME_ORIGIN = "frames/time_origin_s"
"""Scalar: the source time of t = 0 (0 until t = 0 is found from the data); what a resume adds back."""
KNOWN_METRICS = (
    "hencky_areal",
    "hencky_areal_cum",
    "hencky_paper",
    "hencky_paper_cum",
    "boundary_hencky_cum",
    "cos2theta",
    "q_abs",
    "nematic_order",
    "linear_contractility",
    "kurtosis",
    "activity",
    "valid_fraction",
)
TABLE_METRICS = tuple(o.name for o in OUTPUTS if o.path.startswith("metrics/"))
_COMPRESSION: dict[str, dict[str, Any]] = {
    "lzf": {"compression": "lzf", "shuffle": True},
    "gzip": {"compression": "gzip", "compression_opts": 1, "shuffle": True},
    "none": {},
}
EVENT_DTYPE = np.dtype(
    [("kind", "S32"), ("frame", "<i8"), ("emitted_frame", "<i8"), ("time_s", "<f8"), ("confidence", "<f8"),
     ("detail", "S256")]
)


def _piv_settings(scene: Scene) -> dict[str, Any]:
    from dataclasses import asdict

    from gelstream.analysis.piv_presets import resolve_settings

    p = scene.piv
    try:
        s = asdict(resolve_settings(p.preset, p.window_px, engine=p.engine))
    except Exception as err:  # the workers raise the real error; the archive still opens
        return {"preset": p.preset, "error": str(err)}
    return {"preset": p.preset, "use_predictor": p.use_predictor, **s}


def attach_scales(path: Path) -> int:
    """Tie every dataset's axes to its dimension scales (``frames/time_s``, ``piv/y``, ``piv/x``); the count.

    Run on the closed file: attaching a scale in SWMR mode can hang HDF5, so
    the sink does it once the run is over (a killed run has no scales; its data
    are all there). Axis 0 of a per-pair dataset gets ``frames/time_s``, of the
    raw-frame datasets ``frames/image_time_s``; the two grid axes of a field on
    the PIV grid get ``piv/y`` and ``piv/x``.
    """
    try:
        f = h5py.File(path, "r+", libver=LIBVER, **CHUNK_CACHE)
    except OSError as err:  # a reader holds a lock: the data are complete, only the scales are missing
        log.warning("%s: dimension scales not attached (%s)", path, err)
        return 0
    n = 0
    with f:
        scales = {}
        for name, label in (("frames/time_s", "time since uncaging (s)"), ("frames/image_time_s",
                            "time since uncaging (s)"), ("piv/y", "y (px)"), ("piv/x", "x (px)")):  # fmt: skip
            if name in f:
                f[name].make_scale(label)
                scales[name] = f[name]
        t_pairs = f["frames/time_s"].shape[0] if "frames/time_s" in f else -1
        grid = (f["piv/y"].shape[0], f["piv/x"].shape[0]) if "piv/x" in f and "piv/y" in f else None
        datasets: list[h5py.Dataset] = []
        f.visititems(lambda _, obj: datasets.append(obj) if isinstance(obj, h5py.Dataset) else None)
        for ds in datasets:
            key = ds.name.lstrip("/")
            if key in scales or ds.ndim == 0 or key == "events":
                continue
            time_scale = "frames/image_time_s" if key in ("frames/image", "frames/image_index") else "frames/time_s"
            if time_scale in scales and ds.shape[0] == scales[time_scale].shape[0] and (
                time_scale != "frames/time_s" or ds.shape[0] == t_pairs
            ):
                ds.dims[0].attach_scale(scales[time_scale])
                ds.dims[0].label = "time"
                n += 1
            if grid is not None and ds.ndim == 3 and ds.shape[1:] == grid and key.split("/")[0] != "frames":
                ds.dims[1].attach_scale(scales["piv/y"])
                ds.dims[1].label = "y"
                ds.dims[2].attach_scale(scales["piv/x"])
                ds.dims[2].label = "x"
                n += 2
    return n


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
    frame_shape, frame_dtype : optional
        The frames' shape and dtype (the run-start document has them): ``/frames/image``
        is created with the file; without them, at the first frame.
    block_rows, block_s : optional
        Pair rows written per block, and the longest a pair waits for its block (module docstring);
        default 1: every pair written at once.
    """

    def __init__(
        self, path: Path, scene: Scene, *, run_id: str, versions: dict[str, str], overwrite: bool, has_truth: bool,
        frame_shape: tuple[int, ...] | None = None, frame_dtype: str | None = None, block_rows: int = 1,
        block_s: float = BLOCK_S,
    ) -> None:
        self.path = claim_output(Path(path), overwrite=overwrite)
        self._init_state(scene, has_truth, block_rows=block_rows, block_s=block_s)
        f = h5py.File(self.path, "w", libver=LIBVER, **CHUNK_CACHE)
        self._f = f
        f.attrs["scene"] = scene.model_dump_json()
        f.attrs["versions"] = json.dumps(versions, sort_keys=True)
        f.attrs["schema_version"] = HDF5_SCHEMA_VERSION
        f.attrs["run_id"] = run_id
        f.attrs["pixel_size_um"] = float(scene.pixel_size_um)
        f.attrs["interval_s"] = float(scene.interval_s) if scene.interval_s is not None else np.nan
        f.attrs["uncaging_time_s"] = float(scene.uncaging_time_s) if scene.uncaging_time_s is not None else np.nan
        method = scene.uncaging_method()
        f.attrs["uncaging_time_from"] = {
            "scene": "scene: uncaging_time_s (s from the first frame)",
            "channel": "to be found from the uncaging channel's step (see run_stop)",
            "flash": "to be found from a flash in the analysed channel (see run_stop)",
            "none": "no uncaging search: t = 0 at the first frame",
        }.get(method, method)
        f.attrs["piv_settings"] = json.dumps(_piv_settings(scene), sort_keys=True, default=str)
        f.attrs["hdf5_library"] = h5py.version.hdf5_version
        commit = prefetched_git_commit()
        if commit:
            f.attrs["git_commit"] = commit
        for g in ("frames", "piv", "metrics", "maps"):
            f.create_group(g)
        self._ds: dict[str, h5py.Dataset] = {}  # open handles: looking names up costs more than writing
        self._pair: list[h5py.Dataset] = []  # datasets with one row per pair
        self._series("frames/index", (), "<i8", 0, 0)
        self._series("frames/time_s", (), "<f8", np.nan, 0)
        for name in dict.fromkeys((*KNOWN_METRICS, *TABLE_METRICS)):
            self._series(f"metrics/{name}", (), np.float64, np.nan, 0)
        ev = f.create_dataset("events", (0,), maxshape=(None,), chunks=(64,), dtype=EVENT_DTYPE)
        ev.attrs.update(attributes("events"))
        for name, dt in (("frames/uncaging_signal", "<f8"), ("frames/uncaging_signal_index", "<i8")):
            self._describe(f.create_dataset(name, (0,), maxshape=(None,), chunks=(256,), dtype=dt))
        self._describe(f.create_dataset(TIME_ORIGIN, data=0.0))
        if has_truth:
            f.create_group("truth")
            self._series("truth/mean_areal_hencky", (), np.float64, np.nan, 0)
            self._series("truth/detached", (), np.int8, -1, 0)
        if self.keep_frames and frame_shape is not None and frame_dtype is not None:
            self._create_image_datasets(tuple(int(d) for d in frame_shape), np.dtype(frame_dtype))
        f.swmr_mode = True  # readers may open from now on
        f.flush()

    def _init_state(self, scene: Scene, has_truth: bool, *, block_rows: int = 1, block_s: float = BLOCK_S) -> None:
        if block_rows < 1 or not block_s >= 0:
            raise bad_value("block_rows" if block_rows < 1 else "block_s", block_rows if block_rows < 1 else block_s,
                            "give at least 1 pair per block and a wait of 0 s or more")
        self.block_rows, self.block_s = int(block_rows), float(block_s)
        self._rows: list[dict[str, Any]] = []  # pair rows waiting for their block: dataset name -> value
        self._rows_since = 0.0  # monotonic time of the oldest row waiting
        self._rows_written = 0  # pair rows in the file (/frames/index)
        self.hold_rows = False  # keep the pair rows back (the aggregator, until the run's rerun recording exists)
        self.keep_frames = scene.outputs.keep_frames
        self.frames_compression = scene.outputs.frames_compression
        self._direct_frames: bool | None = None  # /frames/image takes chunks deflated here (known at its first frame)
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
        self._unflushed = False  # written since the last flush
        self._laid_out = False  # the datasets of the first pair exist
        self._settings_used: dict[str, Any] | None = None

    @classmethod
    def reopen(cls, path: Path, scene: Scene, *, has_truth: bool, block_rows: int = 1,
               block_s: float = BLOCK_S) -> Hdf5Sink:
        """Go on writing a ``run.h5`` that `gelstream.stream.resume.prepare_resume` made ready (append mode).

        Every per-pair and per-frame dataset keeps its rows; the writes that follow append after
        them, exactly as the live sink does, and the file enters SWMR mode again.

        Parameters
        ----------
        path : Path
            The prepared file (writable: not flagged open by a dead writer).
        scene : Scene
            The run's scene (as recorded).
        has_truth : bool
            The source carries ground truth.
        """
        from gelstream.stream.resume import pair_datasets

        self = cls.__new__(cls)
        self.path = Path(path)
        self._init_state(scene, has_truth, block_rows=block_rows, block_s=block_s)
        f = self._f = h5py.File(self.path, "r+", libver=LIBVER, **CHUNK_CACHE)
        self._ds = {}
        self._pair = []
        for name in pair_datasets(f):
            self._ds[name] = f[name]
            self._pair.append(f[name])
        if "piv/u" in f:
            self._laid_out = True
            self._grid = (f["piv/x"][()], f["piv/y"][()])
        if "piv_settings_used" in f.attrs:
            self._settings_used = json.loads(f.attrs["piv_settings_used"])
        if TIME_ORIGIN not in f:
            f.create_dataset(TIME_ORIGIN, data=0.0)
            self._describe(f[TIME_ORIGIN])
        self.counts["frames"] = int(f["frames/image"].shape[0]) if "frames/image" in f else 0
        self.counts["results"] = self._rows_written = int(f["frames/index"].shape[0])
        self.counts["events"] = int(f["events"].shape[0])
        f.swmr_mode = True
        f.flush()
        return self

    # -- helpers ------------------------------------------------------------------------
    @property
    def swmr(self) -> bool:
        """True once SWMR mode has started."""
        return bool(self._f.swmr_mode) if not self._closed else False

    def _d(self, key: str) -> h5py.Dataset:
        ds = self._ds.get(key)
        if ds is None:
            ds = self._ds[key] = self._f[key]
        return ds

    def _series(
        self, name: str, shape: tuple[int, ...], dtype: Any, fill: Any, length: int, *, compress: bool = False
    ) -> h5py.Dataset:
        """Create a per-pair dataset (rows grow with the pairs), describe it, register its handle."""
        ds = self._ds[name] = self._f.create_dataset(
            name,
            (length, *shape),
            # an empty grid (frames smaller than one window) still needs positive chunk dimensions
            maxshape=(None, *(d if d else None for d in shape)),
            chunks=(1, *(max(d, 1) for d in shape)) if shape else (256,),
            dtype=dtype,
            fillvalue=fill,
            **(_COMPRESSION["gzip"] if compress else {}),
        )
        self._describe(ds)
        self._pair.append(ds)
        return ds

    def _describe(self, ds: h5py.Dataset) -> None:
        attrs = attributes(ds.name)
        if attrs["units"] == "unknown":
            log.info("%s: %s is not in the outputs table (stream/sinks/outputs_table.py)", self.path, ds.name)
        ds.attrs.update(attrs)

    def _create_image_datasets(self, shape: tuple[int, ...], dtype: np.dtype) -> None:
        f = self._f
        f.create_dataset("frames/image", (0, *shape), maxshape=(None, *shape), chunks=(1, *shape), dtype=dtype,
                         **_COMPRESSION[self.frames_compression])  # fmt: skip
        for name, dt in (("frames/image_index", "<i8"), ("frames/image_time_s", "<f8")):
            f.create_dataset(name, (0,), maxshape=(None,), chunks=(256,), dtype=dt)
        for name in ("frames/image", "frames/image_index", "frames/image_time_s"):
            self._describe(f[name])

    @staticmethod
    def _map_kind(arr: np.ndarray) -> tuple[Any, Any]:
        if arr.dtype == np.bool_:
            return (np.bool_, False)
        if np.issubdtype(arr.dtype, np.integer):
            return (arr.dtype, 0)  # masks and labels stay integers (a uint8 mask is 4x smaller than float32)
        return (np.float32, np.nan)

    def _create_pair_datasets(self, r: PairResult) -> None:
        """The datasets whose shape or name the first pair tells (PIV grid, maps, new metrics, truth)."""
        f, fld = self._f, r.field
        ny, nx = fld.shape
        for axis, values in (("x", fld.x), ("y", fld.y)):
            self._describe(f.create_dataset(f"piv/{axis}", data=np.asarray(values, np.float64)))
        for name in ("u", "v", "quality"):
            self._series(f"piv/{name}", (ny, nx), np.float32, np.nan, 0)
        self._series("piv/valid", (ny, nx), np.bool_, False, 0)
        for name in PIV_DEVIATIONS:
            self._series(f"piv/{name}", (), np.bool_, False, 0)
        for name in r.metrics:
            if f"metrics/{name}" not in self._ds:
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
            for key in extra_truth_scalars(r.truth):
                if f"truth/{key}" not in self._ds:
                    self._series(f"truth/{key}", (), np.float64, np.nan, 0)
        self._grid = (np.asarray(fld.x), np.asarray(fld.y))
        self._settings_used = dict(fld.settings or {})
        self._laid_out = True
        self._f.flush()  # a SWMR reader opening now finds them (their rows come with the first block)

    # -- Sink API -----------------------------------------------------------------------
    def set_time_origin(self, offset_s: float) -> None:
        """The uncaging was found ``offset_s`` after the old t = 0: shift every time written so far."""
        if self._closed:
            return
        for row in self._rows:  # the rows still waiting shift with the others
            row["frames/time_s"] = row["frames/time_s"] - offset_s
        for name in ("frames/time_s", "frames/image_time_s"):
            if name in self._f and self._f[name].shape[0]:
                ds = self._f[name]
                ds[:] = ds[:] - offset_s
        ev = self._f["events"]
        if ev.shape[0]:
            rows = ev[:]
            rows["time_s"] -= offset_s
            ev[:] = rows
        if TIME_ORIGIN in self._f:  # a resume needs the source's own times back (root attributes come at close)
            origin = self._f[TIME_ORIGIN]
            origin[()] = float(origin[()]) + float(offset_s)
        self._f.flush()

    def write_frame(self, frame: Frame, *, flush: bool = True, chunk: bytes | None = None) -> None:
        """Store the frame's uncaging signal, and the raw frame in ``/frames/image`` (when ``keep_frames``); flush.

        ``flush=False`` leaves the flush to the next `write_result` or `flush` (the aggregator records a
        frame and analyses a pair in one turn: one flush for both). ``chunk``: the frame's stored chunk
        already made (`frame_chunk`, e.g. in a thread as the frame arrived); used only when the dataset
        takes direct chunks (gzip frames), else ignored.
        """
        if self._closed:
            return
        sig, sig_index = self._d("frames/uncaging_signal"), self._d("frames/uncaging_signal_index")
        n = sig.shape[0]
        sig.resize(n + 1, axis=0)
        sig_index.resize(n + 1, axis=0)
        sig[n] = np.nan if frame.uncaging_signal is None else float(frame.uncaging_signal)
        sig_index[n] = frame.index
        self._unflushed = True
        if not self.keep_frames:
            if flush:
                self.flush()
            return
        img = np.asarray(frame.image)
        f = self._f
        if "frames/image" not in f:
            self._create_image_datasets(img.shape, img.dtype)  # the run start gave no frame shape
        ds = self._d("frames/image")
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
            self._d(name).resize(n + 1, axis=0)
        if self._direct_frames is None:
            self._direct_frames = direct_writable(ds)
        if self._direct_frames:  # shuffle + deflate here (frame_chunk.py): ~10x faster than HDF5's filters
            write_chunk(ds, n, chunk if chunk is not None else deflated_chunk(img))
        else:
            ds[n] = img
        self._d("frames/image_index")[n] = frame.index
        self._d("frames/image_time_s")[n] = frame.time_s
        self.counts["frames"] += 1
        if flush:
            self.flush()

    def frame_chunk(self, image: np.ndarray) -> bytes | None:
        """The chunk `write_frame` would store for ``image`` (None when frames are not deflated here).

        Thread-safe (touches no HDF5 object): the aggregator makes it while the frame waits for its turn.
        """
        if not self.keep_frames or self.frames_compression != "gzip":
            return None
        return deflated_chunk(np.asarray(image))

    flush_later = True
    """`write_frame` takes ``flush=False`` (the aggregator looks for this)."""

    def flush(self) -> None:
        """Write the waiting pair rows when their block is due, and flush what was written since the last flush."""
        if self._closed:
            return
        if self._rows and self._due():
            self.write_rows()
        if self._unflushed:
            self._f.flush()
            self._unflushed = False

    def _due(self) -> bool:
        if self.hold_rows and len(self._rows) < HOLD_MAX_ROWS:
            return False
        return len(self._rows) >= self.block_rows or time.monotonic() - self._rows_since >= self.block_s

    def write_rows(self) -> None:
        """Write every pair row waiting for its block (one resize and one write per dataset), then flush.

        ``/frames/index`` grows last: a SWMR reader that sees row t finds it in every other dataset too.
        Written whatever `hold_rows` says.
        """
        rows = self._rows
        if self._closed or not rows:
            return
        f, index = self._f, self._d("frames/index")
        t0, k = self._rows_written, len(rows)
        for ds in self._pair:
            if ds is not index:
                ds.resize(t0 + k, axis=0)
        names = dict.fromkeys(name for row in rows for name in row if name != "frames/index")
        for name in names:
            ds = self._d(name)
            values = [row.get(name, _MISSING) for row in rows]
            if all(v is not _MISSING for v in values):
                ds[t0:t0 + k] = np.stack([np.asarray(v, ds.dtype) for v in values])
            else:  # rows without it keep the fill value
                for i, v in enumerate(values):
                    if v is not _MISSING:
                        ds[t0 + i] = v
        f.flush()
        index.resize(t0 + k, axis=0)
        index[t0:t0 + k] = np.array([row["frames/index"] for row in rows], np.int64)
        f.flush()
        self._rows = []
        self._rows_written = t0 + k
        self._unflushed = False

    def write_result(self, result: PairResult) -> None:
        """Append one pair: index, time, PIV field, metrics, maps, truth (written in blocks, see `write_rows`)."""
        if self._closed:
            return
        r = result
        if not self._laid_out:
            self._create_pair_datasets(r)
        elif self._settings_used is None:  # a resumed file whose first writer died before closing
            self._settings_used = dict(r.field.settings or {})
        t = self._rows_written + len(self._rows)
        row: dict[str, Any] = {"frames/time_s": r.time_s}
        fld = r.field
        gx, gy = self._grid if self._grid is not None else (self._d("piv/x")[()], self._d("piv/y")[()])
        same = fld.shape == self._d("piv/u").shape[1:] and np.allclose(fld.x, gx) and np.allclose(fld.y, gy)
        if same:
            row["piv/u"], row["piv/v"], row["piv/valid"], row["piv/quality"] = fld.u, fld.v, fld.valid, fld.quality
        else:
            self.counts["piv_grid_changes"] += 1
            log.warning(
                "%s: pair %d has PIV grid %s, the file holds %s: stored as NaN",
                self.path,
                r.index,
                fld.shape,
                self._d("piv/u").shape[1:],
            )
        for name, value in piv_deviations(fld.settings).items():
            row[f"piv/{name}"] = value
        for name, raw in r.metrics.items():
            key = f"metrics/{name}"
            try:
                value = metric_value(raw)
            except TypeError:
                self.counts["skipped_metrics"] += 1
                log.warning("%s: metric %s of pair %d is %r, not a number: not stored", self.path, name, r.index, raw)
                continue
            if key in self._ds:
                row[key] = value
            else:
                self._late_value(key, t, value)
        for name, arr in r.maps.items():
            self._write_map(name, np.asarray(arr), t, r.index, row)
        if self.has_truth and r.truth:
            self._write_truth(r, t, row)
        self.counts["results"] += 1
        row["frames/index"] = r.index
        if not self._rows:
            self._rows_since = time.monotonic()
        self._rows.append(row)
        if self._due():
            self.write_rows()

    def _late_value(self, key: str, t: int, value: Any) -> None:
        if key not in self._late:
            self.counts["late_metrics"] += 1
            log.info("%s: %s first appears at row %d, after the first pair: written at close", self.path, key, t)
        self._late.setdefault(key, {})[t] = value

    def _write_map(self, name: str, arr: np.ndarray, t: int, index: int, row: dict[str, Any]) -> None:
        key = f"maps/{name}"
        if key not in self._ds:
            self._late_value(key, t, arr.copy())
            return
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
        row[key] = arr.copy()  # written with its block: the caller's array may change meanwhile

    def _write_truth(self, r: PairResult, t: int, row: dict[str, Any]) -> None:
        truth = r.truth
        if "u_px" in truth and "v_px" in truth:
            row["truth/u"] = truth_on_grid(truth, "u_px", r.field.x, r.field.y)
            row["truth/v"] = truth_on_grid(truth, "v_px", r.field.x, r.field.y)
        for name in ("hencky_window_cum", "hencky_stencil_cum"):
            if name in truth and f"truth/{name}" in self._ds:
                row[f"truth/{name}"] = truth_on_grid(
                    truth, name, r.field.x, r.field.y, coords=("window_x_px", "window_y_px")
                )
        if "mean_areal_hencky" in truth:
            row["truth/mean_areal_hencky"] = float(truth["mean_areal_hencky"])
        if "detached" in truth:
            row["truth/detached"] = int(bool(truth["detached"]))
        if truth.get("detach_frame") is not None:
            self._truth_meta.setdefault("detach_frame", int(truth["detach_frame"]))
        for key, value in extra_truth_scalars(truth).items():
            name = f"truth/{key}"
            if name in self._ds:
                row[name] = value
            else:
                self._late_value(name, t, value)

    def write_event(self, event: Event) -> None:
        """Append one row to ``/events``; flush (the pair rows waiting come with their block)."""
        if self._closed:
            return
        ds = self._f["events"]
        n = ds.shape[0]
        ds.resize(n + 1, axis=0)
        row = np.zeros((), EVENT_DTYPE)
        row["kind"], row["frame"], row["time_s"] = _utf8(event.kind, 32), event.frame, event.time_s
        emitted = getattr(event, "emitted_frame", None)
        row["emitted_frame"] = -1 if emitted is None else int(emitted)
        row["confidence"], row["detail"] = event.confidence, _utf8(event.detail, 256)
        ds[n] = row
        self.counts["events"] += 1
        self._f.flush()

    def write_offline(self, arrays: dict[str, np.ndarray]) -> None:
        """Store whole-run arrays under ``/offline/<name>`` (once, before `close`; a name already there is kept)."""
        if self._closed:
            return
        self.write_rows()
        g = self._f.require_group("offline")
        for name, arr in arrays.items():
            if name in g:
                self.counts.setdefault("skipped_offline", 0)
                self.counts["skipped_offline"] += 1
                continue
            arr = np.asarray(arr)
            self._describe(g.create_dataset(name, data=arr, compression="gzip" if arr.size >= 4096 else None))
        self._f.flush()

    def close(self, run_stop: dict[str, Any]) -> None:
        """Write late metrics and maps, ``run_stop`` and counts, then close (idempotent)."""
        if self._closed:
            return
        try:
            self.write_rows()  # every pair waiting
        except Exception as err:  # the file must still close, with what it holds
            self.counts["rows_lost"] = len(self._rows)
            log.error("%s: %d pair row(s) could not be written at close: %s", self.path, len(self._rows), err)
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
                for key in ("detach_frame_edge", "detach_frame_outline"):
                    if key in meta:
                        f["truth"].attrs[key] = int(meta[key]) if meta[key] is not None else -1
                f["truth"].attrs["truth_meta"] = json.dumps(meta, default=str)
            unc = run_stop.get("uncaging") or {}
            if unc.get("note"):
                f.attrs["uncaging_time_from"] = str(unc["note"])
            if unc.get("found") and unc.get("frame") is not None:
                f.attrs["uncaging_frame"] = int(unc["frame"])
                if unc.get("method") != "scene" and unc.get("offset_s") is not None:
                    f.attrs["uncaging_time_s"] = float(unc["offset_s"])
            if self._settings_used:
                f.attrs["piv_settings_used"] = json.dumps(self._settings_used, sort_keys=True, default=str)
            f.attrs["run_stop"] = json.dumps(run_stop, default=str)
            f.attrs["sink_counts"] = json.dumps(self.counts)
            f.flush()
        finally:
            f.close()
        attach_scales(self.path)
