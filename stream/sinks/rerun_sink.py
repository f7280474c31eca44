"""``run.rrd``: a rerun recording of the run for looking at it (HDF5 is the archive).

Entity paths mirror the pipeline:

- ``camera/image``: the frame, block-averaged by ``outputs.rerun_image_downsample``
  (the logged image's pixel grid; everything spatial is drawn on it);
- ``camera/image/piv``: the valid PIV vectors as ``Arrows2D``, lengths multiplied
  by `ARROW_SCALE` (stated in the view's name); rejected (replaced) vectors are
  drawn faint and thin;
- ``camera/image/gel_outline``: the outline of the segmented gel (``LineStrips2D``);
- ``strain/<name>``: each per-pair map on the PIV grid, colour-mapped (blue - white -
  red, a fixed symmetric range `MAP_RANGES` stated in the view's name) and placed
  on the frame's pixel grid by a static ``Transform3D``; ``gel_mask`` is drawn as
  the outline, not as an image;
- ``metrics/<name>``: every scalar metric as ``Scalars`` (and ``truth_*`` for a
  simulated source), named and coloured by a static ``SeriesLines``;
- ``markers/<kind>``: each event as a point on the accumulated strain curve;
- ``events``: the event log (``TextLog``); ``description``: the run (``TextDocument``).

Timelines: ``frame`` (sequence, the frame index) and ``time_since_uncaging``
(duration, s). The blueprint (`blueprint`) groups the series by kind and scale
(`SERIES_VIEWS`). Chunks: the scalar series are kept in memory and sent as one
column each at close, the batcher writes the images in small batches (`FLUSH_TICK_S`: flat memory),
and at close ``rerun rrd optimize`` merges the chunks per entity (`optimize_rrd`), so a run has tens of
chunks, not one per row (the web viewer loads it in seconds). With ``outputs.rerun_serve`` the series are
logged live instead, and the recording is also served to a live viewer over gRPC, bound to 127.0.0.1 only
(``rerun+http://127.0.0.1:PORT/proxy``). This sink never spawns the viewer; the
``rerun`` viewer application records usage analytics unless ``rerun analytics
disable`` has been run (DESIGN §7).
"""

from __future__ import annotations

import logging
import time
from array import array
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from gelstream.analysis.events import Event
from gelstream.stream.frame import Frame
from gelstream.stream.results import PairResult
from gelstream.stream.scene import Scene
from gelstream.stream.sinks.base import claim_output, metric_value
from gelstream.stream.sinks.outputs_table import describe, label
from gelstream.stream.sockets import check_port_free

log = logging.getLogger(__name__)

ARROW_SCALE = 30.0
"""Arrow length per pixel of displacement (sub-pixel motion made visible; stated in the frame view's name)."""
APPLICATION_ID = "gelstream"
FLUSH_TICK_S = 2.0
FLUSH_BYTES = 4 * 2**20
"""The batcher writes its chunks every `FLUSH_TICK_S` or `FLUSH_BYTES` of data, whichever comes first. A short
tick keeps the sink's memory flat: measured at 12 frames/s of 512² (tools/soak.py rates), a 2 s tick stays
within +50 MiB, while 10 s ticks grew by 120-250 MiB over 1 500 frames (rows waiting cost several times their
bytes). The many small chunks are merged at close (`OPTIMIZE_MAX_BYTES`)."""
LIVE_SERVER_MEMORY = "256MiB"
"""What the live gRPC server keeps for viewers that connect late (oldest dropped first; rerun's default 1 GiB
would let the aggregator grow by that much during a long live run)."""
OPTIMIZE_MAX_BYTES = 256 * 2**20
"""At close, a recording up to this size is rewritten by ``rerun rrd optimize`` (chunks merged per entity: the
viewer loads it in seconds; ~0.2 s for the demo's 3 MiB). Larger ones stay as written (memory at close)."""
PALETTE = ((0, 114, 178), (213, 94, 0), (0, 158, 115), (204, 121, 167), (230, 159, 0), (86, 180, 233),
           (0, 0, 0))  # fmt: skip
"""Okabe-Ito, as in `gelstream.tools.figstyle`."""
NOISE_GREY = (150, 150, 150)
OUTLINE_COLOR = (255, 215, 0)
MAP_RANGES = {"hencky_areal_cum_field": 0.25}
"""Symmetric colour range of each map (+- value, units of the map); every other map: `MAP_RANGE_DEFAULT`."""
MAP_RANGE_DEFAULT = 0.02
SERIES_VIEWS: tuple[tuple[str, tuple[str, ...], tuple[float, float] | None], ...] = (
    ("strain, accumulated (1; contraction < 0)",
     ("hencky_areal_cum", "hencky_paper_cum", "boundary_hencky_cum", "boundary_hencky_paper_cum",
      "truth_hencky_areal_cum"), None),
    ("order (1)", ("cos2theta", "q_abs", "q_abs_noise_floor", "nematic_order", "nematic_order_noise_floor"),
     (-1.0, 1.0)),
    ("kurtosis (1; Gaussian = 3)", ("kurtosis",), None),
    ("activity <sigma^2> (model units)", ("activity",), None),
    ("strain per step (1)", ("hencky_areal", "hencky_paper", "linear_contractility", "truth_mean_areal_hencky"),
     None),
    ("PIV valid fraction (1)", ("valid_fraction",), (0.0, 1.0)),
    ("excluded windows (count)", ("n_no_direction", "n_no_gradient", "n_invalid_j", "n_lost_points"), None),
    ("gel area (um^2)", ("gel_area_um2",), None),
    ("uncaging signal (ADU)", ("uncaging_signal",), None),
)  # fmt: skip
"""Time-series views: name (kind and unit), the metrics in it, a fixed y range or None."""
MAIN_SERIES_VIEWS = 4
"""The first views are shown side by side; the others are tabs."""
MAP_VIEWS = ("hencky_areal_cum_field", "hencky_areal", "exx", "eyy", "exy")
EVENT_MARKERS = {"uncaging": "Diamond", "stall_end": "Circle", "detachment": "Cross", "hourglass": "Square",
                 "local_rupture": "Asterisk", "global_rupture": "Plus", "partial_slip": "Up"}  # fmt: skip
_EXTRA_LABELS = {"truth_hencky_areal_cum": "true areal Hencky strain, accumulated",
                 "truth_mean_areal_hencky": "true areal Hencky strain per step"}  # fmt: skip


def downsample(image: np.ndarray, factor: int) -> np.ndarray:
    """Block mean over ``factor x factor`` pixels (ragged edges cropped); NaN stays NaN.

    Integer images come back in their own dtype (rounded mean, half the bytes of
    float32 in the recording), float images as float32.
    """
    img = np.asarray(image)
    if factor <= 1:
        return img
    h, w = (img.shape[0] // factor) * factor, (img.shape[1] // factor) * factor
    if h == 0 or w == 0:
        return img[::factor, ::factor]
    if img.dtype.kind in "ui" and img.dtype.itemsize <= 2 and factor <= 15:
        # the block sums are exact integers below 2**24 (float32's exact range): the same float32 mean as below,
        # from factor**2 strided adds instead of a reduction over two strided axes (~5x faster at 512²)
        acc = np.zeros((h // factor, w // factor), np.int32)
        for i in range(factor):
            for j in range(factor):
                acc += img[i:h:factor, j:w:factor]
        return np.rint(acc.astype(np.float32) / np.float32(factor * factor)).astype(img.dtype)
    blocks = img[:h, :w].astype(np.float32).reshape(h // factor, factor, w // factor, factor)
    mean = blocks.mean(axis=(1, 3))
    return np.rint(mean).astype(img.dtype) if img.dtype.kind in "ui" else mean


SHORT_LABELS = {"hencky_areal_cum": "areal (PIV field)", "hencky_paper_cum": "paper's (PIV field)",
                "boundary_hencky_cum": "boundary", "boundary_hencky_paper_cum": "paper's boundary",
                "truth_hencky_areal_cum": "truth (areal)"}  # fmt: skip
"""Legend names in the accumulated-strain view, whose name says "strain, accumulated": a narrow legend in the
empty lower left of a half-width plot, clear of the curves (the long names are in run.h5's attributes)."""


def series_label(name: str) -> str:
    """The words a series is shown with (from the outputs table; shorter in the accumulated-strain view)."""
    return SHORT_LABELS.get(name) or _EXTRA_LABELS.get(name) or label(f"metrics/{name}")


def series_style(name: str) -> tuple[str, tuple[int, int, int], float]:
    """Name, colour and width of a series: Okabe-Ito by its place in its view, noise floors grey and thin."""
    group = next((ms for _, ms, _ in SERIES_VIEWS if name in ms), ())
    i = group.index(name) if name in group else 0
    noise = name.endswith("noise_floor")
    color = NOISE_GREY if noise else (90, 90, 90) if name.startswith("truth_") else PALETTE[i % len(PALETTE)]
    return series_label(name), color, 1.0 if noise else 2.0


GROUPED = frozenset(m for _, ms, _ in SERIES_VIEWS for m in ms)
OTHER_ENTITY = "metrics/other"
"""The diagnostics in no view of their own: one entity, one series each (all are in run.h5)."""


MAP_SHORT = {"hencky_areal_cum_field": "accum. areal", "hencky_areal": "areal/step", "exx": "Exx/step",
             "eyy": "Eyy/step", "exy": "Exy/step"}  # fmt: skip


def map_view_name(name: str) -> str:
    """``"Exx/step ±0.02 (1)"``: the map, its fixed colour range (blue -, red +) and its unit, short enough to read."""
    r = MAP_RANGES.get(name, MAP_RANGE_DEFAULT)
    units = describe(f"maps/{name}").units
    return f"{MAP_SHORT.get(name, label(f'maps/{name}'))} ±{r:g} ({units})"


def frame_view_name() -> str:
    """The frame view's name, with the arrow scale."""
    return f"frame · valid PIV vectors ×{ARROW_SCALE:g} (faint: rejected) · gel outline"


def _series_view(
    name: str, metrics: tuple[str, ...], y_range: tuple[float, float] | None, *, main: bool = False
) -> rrb.TimeSeriesView:
    whole_run = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    return rrb.TimeSeriesView(
        name=name, origin="/", contents=[f"metrics/{m}" for m in metrics] + (
            ["markers/**"] if metrics[0] == "hencky_areal_cum" else []),
        axis_y=rrb.ScalarAxis(range=y_range, zoom_lock=False) if y_range else None,
        # the main views show the whole run, not the window that follows the time cursor
        axis_x=rrb.TimeAxis(view_range=whole_run) if main else None,
        # the viewer's default legend corner is the lower left, which the curves leave empty (they start near
        # their baseline and move away: a strain falls from 0 to the lower right); a main view of one series
        # shows none (its name says it). Set only where needed: each view property is a blueprint chunk.
        plot_legend=rrb.PlotLegend(visible=False) if main and len(metrics) == 1 else None,
    )  # fmt: skip


def blueprint() -> rrb.Blueprint:
    """The default layout, built from `SERIES_VIEWS` and `MAP_VIEWS`.

    Left: the frame with valid PIV arrows and the gel outline above one view per
    strain map. Right: accumulated strain (with event markers), order, kurtosis
    and activity side by side, the other series in tabs, the event log and the
    run description.
    """
    other = rrb.TimeSeriesView(name="other diagnostics (mixed units, see run.h5)", origin="/",
                               contents=[OTHER_ENTITY])  # fmt: skip
    maps = [rrb.Spatial2DView(name=map_view_name(m), origin="/", contents=[f"strain/{m}", "camera/image/gel_outline"])
            for m in MAP_VIEWS]  # fmt: skip
    main = [_series_view(*v, main=True) for v in SERIES_VIEWS[:MAIN_SERIES_VIEWS]]
    tabs = [_series_view(*v) for v in SERIES_VIEWS[MAIN_SERIES_VIEWS:]] + [other]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name=frame_view_name(), origin="/",
                                  contents=["camera/image", "camera/image/piv", "camera/image/gel_outline"]),
                rrb.Grid(*maps),
                row_shares=[3, 2],
            ),
            rrb.Vertical(
                rrb.Grid(*main, grid_columns=2),
                rrb.Tabs(*tabs),
                rrb.Tabs(rrb.TextLogView(name="events", origin="events"),
                         rrb.TextDocumentView(name="run description", origin="description")),
                row_shares=[4, 2, 1],
            ),
            column_shares=[1, 1],
        ),
        # the viewer opens at the latest frame as the file loads: no real-time replay from frame 0
        rrb.TimePanel(state="collapsed", timeline="frame", play_state="following"),
        collapse_panels=True,
    )  # fmt: skip


def colormap(values: np.ndarray, half_range: float) -> np.ndarray:
    """RGBA uint8 of ``values`` on a blue - white - red scale over ``[-half_range, +half_range]``; NaN transparent.

    Values beyond the range take the end colour (the range is the view's, the data are not clipped).
    """
    v = np.asarray(values, np.float64)
    t = np.clip((v / half_range + 1.0) / 2.0, 0.0, 1.0)
    t = np.nan_to_num(t, nan=0.5)
    blue, white, red = np.array([33, 102, 172.0]), np.array([247, 247, 247.0]), np.array([178, 24, 43.0])
    lo = t[..., None] < 0.5
    a = np.where(lo, t[..., None] * 2, (t[..., None] - 0.5) * 2)
    rgb = np.where(lo, blue + (white - blue) * a, white + (red - white) * a)
    alpha = np.where(np.isfinite(v), 230, 0)[..., None]
    return np.concatenate([np.rint(rgb), alpha], axis=-1).astype(np.uint8)


def outline_strips(mask: np.ndarray) -> list[np.ndarray]:
    """The outer contours of a mask as closed line strips in pixel coordinates (pixel centres at +0.5)."""
    m = (np.asarray(mask) > 0).astype(np.uint8)
    if not m.any():
        return []
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    strips = []
    for c in contours:
        pts = c[:, 0, :].astype(np.float32) + 0.5
        if len(pts) >= 2:
            strips.append(np.vstack([pts, pts[:1]]))
    return strips


class RerunSink:
    """Writes ``run.rrd`` (and optionally serves it live on 127.0.0.1).

    Parameters
    ----------
    path : Path
        The ``.rrd`` file to create.
    scene : Scene
        ``outputs.rerun_image_downsample``, ``rerun_serve``, ``rerun_serve_port``.
    run_id : str
        The recording id.
    overwrite : bool
        Replace an existing file.
    delay_s : float
        Sleep this long before logging each image set (a frame, a pair's arrows and maps): a slow
        sink on purpose, for the tests and benchmarks of `BackgroundSink`. 0 in real runs.
    """

    def __init__(self, path: Path, scene: Scene, *, run_id: str, overwrite: bool, delay_s: float = 0.0) -> None:
        self.path = claim_output(Path(path), overwrite=overwrite)
        self.delay_s = float(delay_s)
        self.downsample = scene.outputs.rerun_image_downsample
        self.live = bool(scene.outputs.rerun_serve)
        self.counts: dict[str, int] = {"frames": 0, "results": 0, "events": 0}
        self._closed = False
        self.chunks_merged = False  # set at close: `optimize_rrd` merged the chunks
        self.has_footer = False  # set at close: the file has its footer (chunk manifest), `finish_rrd`
        self._frame_shape: tuple[int, ...] | None = None
        self._series: dict[str, tuple[array, array, array]] = {}  # compact: 24 bytes per point
        self._styled: set[str] = set()
        self._truth_cum = 0.0
        self._events: list[Event] = []
        batcher = rr.ChunkBatcherConfig.LOW_LATENCY() if self.live else rr.ChunkBatcherConfig(
            flush_tick=FLUSH_TICK_S, flush_num_bytes=FLUSH_BYTES, flush_num_rows=1_000_000)  # fmt: skip
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=run_id, batcher_config=batcher)
        # no footer while it runs: rerun keeps every chunk's manifest entry in memory until the footer is
        # written (linear in the chunks, ~4 MiB per 1 000 frames of the soak); `finish_rrd` adds it at close
        sinks: list[Any] = [rr.FileSink(str(self.path), write_footer=False)]
        self.server_uri: str | None = None
        if self.live:
            # rerun's server only logs a failed bind (and a viewer would then reach someone else's server)
            check_port_free("127.0.0.1", scene.outputs.rerun_serve_port, name="outputs.rerun_serve_port")
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=scene.outputs.rerun_serve_port,
                                       server_memory_limit=LIVE_SERVER_MEMORY)  # fmt: skip
            self.server_uri = server.uri
            sinks.append(server)
            log.info("rerun live viewer: rerun --connect %s", self.server_uri)
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.rec.log("description", rr.TextDocument(_description(scene), media_type="text/markdown"), static=True)
        if self.live:
            for kind, marker in EVENT_MARKERS.items():
                style = rr.SeriesPoints(names=kind.replace("_", " "), markers=marker, colors=(0, 0, 0),
                                        marker_sizes=6.0)  # fmt: skip
                self.rec.log(f"markers/{kind}", style, static=True)

    def _time(self, index: int, time_s: float) -> None:
        self.rec.set_time("frame", sequence=int(index))
        self.rec.set_time("time_since_uncaging", duration=float(time_s))

    def _scalar(self, name: str, index: int, time_s: float, value: float) -> None:
        if self.live:
            if name not in self._styled:
                self._styled.add(name)
                label_, color, width = series_style(name)
                style = rr.SeriesLines(names=label_, colors=color, widths=width)
                self.rec.log(f"metrics/{name}", style, static=True)
            self.rec.log(f"metrics/{name}", rr.Scalars(value))
            return
        frames, times, values = self._series.setdefault(name, (array("q"), array("d"), array("d")))
        frames.append(int(index))
        times.append(float(time_s))
        values.append(float(value))

    def write_frame(self, frame: Frame) -> None:
        """Log the downsampled frame at ``camera/image`` and its uncaging signal at ``metrics/uncaging_signal``."""
        if self._closed:
            return
        self._slow()
        self._time(frame.index, frame.time_s)
        self._frame_shape = tuple(np.shape(frame.image))
        self.rec.log("camera/image", rr.Image(downsample(frame.image, self.downsample)))
        self.write_frame_scalars(frame)

    def write_frame_scalars(self, frame: Any) -> None:
        """Only the frame's numbers (its uncaging signal): what is kept when its image is dropped."""
        if self._closed:
            return
        if frame.uncaging_signal is not None and np.isfinite(frame.uncaging_signal):
            self._scalar("uncaging_signal", frame.index, frame.time_s, float(frame.uncaging_signal))
        self.counts["frames"] += 1

    def _slow(self) -> None:
        if self.delay_s > 0:
            time.sleep(self.delay_s)

    def _place(self, x: np.ndarray, y: np.ndarray) -> rr.Transform3D:
        """The transform that lays a PIV-grid map's cells onto the logged frame's pixel grid."""
        k = float(self.downsample)
        dx = float(x[1] - x[0]) if len(x) > 1 else 1.0
        dy = float(y[1] - y[0]) if len(y) > 1 else 1.0
        sx, sy = dx / k, dy / k
        tx, ty = (float(x[0]) + 0.5) / k - sx / 2, (float(y[0]) + 0.5) / k - sy / 2
        return rr.Transform3D(translation=[tx, ty, 0.0], scale=[sx, sy, 1.0])

    def write_result(self, result: PairResult) -> None:
        """Log the PIV arrows, the gel outline, the colour-mapped maps and every metric of one pair."""
        if self._closed:
            return
        self._slow()
        r, k = result, float(self.downsample)
        self._time(r.index, r.time_s)
        fld = r.field
        xx, yy = np.meshgrid(np.asarray(fld.x, np.float32), np.asarray(fld.y, np.float32))
        ok = np.isfinite(fld.u) & np.isfinite(fld.v)
        valid = ok & np.asarray(fld.valid, bool)
        origins = (np.c_[xx[ok], yy[ok]] + 0.5) / k
        vectors = np.c_[fld.u[ok], fld.v[ok]].astype(np.float32) * (ARROW_SCALE / k)
        good = valid[ok]
        colors = np.where(good[:, None], [[60, 230, 60, 255]], [[200, 200, 200, 70]]).astype(np.uint8)
        radii = np.where(good, 0.5, 0.2).astype(np.float32)
        self.rec.log("camera/image/piv", rr.Arrows2D(origins=origins, vectors=vectors, colors=colors, radii=radii))
        for name, arr in r.maps.items():
            arr = np.asarray(arr)
            if name == "gel_mask" or arr.dtype == np.bool_ or arr.dtype.kind in "ui":
                if arr.shape == self._frame_shape:
                    arr = downsample(arr.astype(np.uint8), self.downsample)
                    strips = outline_strips(arr)
                    self.rec.log("camera/image/gel_outline", rr.LineStrips2D(strips, colors=OUTLINE_COLOR,
                                                                             radii=0.6))  # fmt: skip
                continue
            if arr.ndim != 2 or arr.shape != fld.shape or 0 in arr.shape:
                continue  # not on the PIV grid: the archive has it
            # the transform rides in the image's row: one chunk per map, not two
            self.rec.log(f"strain/{name}", rr.Image(colormap(arr, MAP_RANGES.get(name, MAP_RANGE_DEFAULT))),
                         self._place(np.asarray(fld.x), np.asarray(fld.y)))  # fmt: skip
        self.write_result_scalars(r)

    def write_result_scalars(self, result: PairResult) -> None:
        """Only the pair's metrics and scalar truth: what is kept when its images are dropped (never less)."""
        if self._closed:
            return
        r = result
        for name, raw in r.metrics.items():
            try:
                value = metric_value(raw)
            except TypeError:
                continue  # counted by the HDF5 sink, the archive
            self._scalar(name, r.index, r.time_s, value)
        if "mean_areal_hencky" in r.truth:
            step = float(r.truth["mean_areal_hencky"])
            self._truth_cum += step if np.isfinite(step) else 0.0
            self._scalar("truth_mean_areal_hencky", r.index, r.time_s, step)
            self._scalar("truth_hencky_areal_cum", r.index, r.time_s, self._truth_cum)
        self.counts["results"] += 1

    def set_time_origin(self, offset_s: float) -> None:
        """The uncaging was found ``offset_s`` after the old t = 0: shift the series not yet sent."""
        for _, times, _ in self._series.values():
            shifted = np.frombuffer(times, np.float64) - offset_s
            times[:] = array("d", shifted.tobytes())

    def write_event(self, event: Event) -> None:
        """Log one event line at ``events`` (and, live, its marker on the strain curve)."""
        if self._closed:
            return
        self._time(event.frame, event.time_s)
        text = f"{event.kind} at frame {event.frame} (t={event.time_s:.3g} s, confidence {event.confidence:.2f})"
        emitted = getattr(event, "emitted_frame", None)
        if emitted is not None and emitted != event.frame:
            text += f", emitted at frame {emitted}"
        if event.detail:
            text += f": {event.detail}"
        self.rec.log("events", rr.TextLog(text, level="WARN" if "rupture" in event.kind else "INFO"))
        self._events.append(event)
        self.counts["events"] += 1

    def _send_columns(self) -> None:
        """The buffered series, one column each, and the event markers on the accumulated strain."""
        other = sorted(n for n in self._series if n not in GROUPED)
        for name, (frames, times, values) in self._series.items():
            if name in other:
                continue
            label_, color, width = series_style(name)
            n = len(values)
            self.rec.send_columns(
                f"metrics/{name}",
                indexes=[rr.TimeColumn("frame", sequence=np.asarray(frames)),
                         rr.TimeColumn("time_since_uncaging", duration=np.asarray(times))],
                columns=[*rr.Scalars.columns(scalars=np.asarray(values)),  # the style rides along: no static chunk
                         *rr.SeriesLines.columns(names=[label_] * n, colors=[color] * n, widths=[width] * n)],
            )  # fmt: skip
        if other:
            self._send_other(other)
        frames, times, values = self._series.get("hencky_areal_cum", ([], [], []))
        at = dict(zip(frames, zip(times, values, strict=True), strict=True))
        marks: dict[str, tuple[list[int], list[float], list[float]]] = defaultdict(lambda: ([], [], []))
        for ev in self._events:
            if ev.frame in at and np.isfinite(at[ev.frame][1]):
                f_, t_, v_ = marks[ev.kind if ev.kind in EVENT_MARKERS else "stall_end"]
                f_.append(int(ev.frame))
                t_.append(at[ev.frame][0])
                v_.append(at[ev.frame][1])
        for kind, (f_, t_, v_) in marks.items():
            n = len(v_)
            self.rec.send_columns(
                f"markers/{kind}",
                indexes=[rr.TimeColumn("frame", sequence=f_), rr.TimeColumn("time_since_uncaging", duration=t_)],
                columns=[*rr.Scalars.columns(scalars=v_),
                         *rr.SeriesPoints.columns(names=[kind.replace("_", " ")] * n, markers=[EVENT_MARKERS[kind]] * n,
                                                  colors=[(0, 0, 0)] * n, marker_sizes=[6.0] * n)],
            )  # fmt: skip

    def _send_other(self, names: list[str]) -> None:
        """The diagnostics in no view: one entity, one series per name, rows on the union of their frames."""
        rows = sorted({(f, t) for n in names for f, t in zip(self._series[n][0], self._series[n][1], strict=True)})
        at = {f: i for i, (f, _) in enumerate(rows)}
        table = np.full((len(rows), len(names)), np.nan)
        for j, n in enumerate(names):
            for f, v in zip(self._series[n][0], self._series[n][2], strict=True):
                table[at[f], j] = v
        m, t = len(names), len(rows)
        colors = np.array([PALETTE[j % len(PALETTE)] for j in range(m)], np.uint8)
        self.rec.send_columns(
            OTHER_ENTITY,
            indexes=[rr.TimeColumn("frame", sequence=[f for f, _ in rows]),
                     rr.TimeColumn("time_since_uncaging", duration=[x for _, x in rows])],
            columns=[*rr.Scalars.columns(scalars=table.ravel()).partition([m] * t),
                     *rr.SeriesLines.columns(names=np.tile([series_label(n) for n in names], t),
                                             colors=np.tile(colors, (t, 1))).partition([m] * t)],
        )  # fmt: skip

    def close(self, run_stop: dict[str, Any]) -> None:
        """Send the series, log the run-stop summary, flush and end the recording (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            if not self.live:
                self._send_columns()
            reason = run_stop.get("reason", "")
            self.rec.log("events", rr.TextLog(f"run stopped: {reason}", level="INFO"))
            self.rec.flush(timeout_sec=30.0)
        finally:
            self.rec.disconnect()
        self.chunks_merged, self.has_footer = finish_rrd(self.path, merge=not self.live)


def finish_rrd(path: Path, *, merge: bool = True) -> tuple[bool, bool]:
    """Give a closed recording, written without a footer, its footer; returns (chunks merged, has a footer).

    Up to `OPTIMIZE_MAX_BYTES` (and ``merge``) `optimize_rrd` merges the chunks and writes the footer in one
    pass; otherwise `add_footer` rewrites it chunk by chunk. Either failing leaves the file as written: a
    valid recording that readers scan whole (slower to open, nothing lost).
    """
    merged = merge and optimize_rrd(path, max_bytes=OPTIMIZE_MAX_BYTES)
    return merged, merged or add_footer(path)


def add_footer(path: Path, *, timeout_s: float = 120.0) -> bool:
    """Write the footer (chunk manifest) of a recording with ``rerun rrd migrate``, on a copy; True when done.

    The copy is migrated (``rerun rrd migrate`` keeps the input as ``*.backup.rrd`` and writes the new file
    in its place), checked to have its footer, then moved over ``path``; on any failure ``path`` is left as
    it was.
    """
    import shutil
    import subprocess

    from rerun_bindings import check_for_rrd_footer

    path = Path(path)
    cli = _rerun_cli()
    if not path.exists() or cli is None:
        return False
    work = path.with_name(f".{path.stem}.footer.rrd")
    backup = work.with_name(f"{work.stem}.backup.rrd")
    try:
        shutil.copyfile(path, work)
        proc = subprocess.run([cli, "rrd", "migrate", str(work)], capture_output=True, text=True,
                              timeout=timeout_s, stdin=subprocess.DEVNULL)  # fmt: skip
        if proc.returncode != 0 or not work.exists() or not check_for_rrd_footer(str(work)):
            log.warning("%s: rerun rrd migrate could not add the footer (%s): kept as written", path,
                        (proc.stderr.strip().splitlines() or ["no message"])[-1])  # fmt: skip
            return False
        work.replace(path)
        return True
    except (OSError, subprocess.TimeoutExpired, ValueError) as err:
        log.warning("%s: rerun rrd migrate could not add the footer (%s): kept as written", path, err)
        return False
    finally:
        work.unlink(missing_ok=True)
        backup.unlink(missing_ok=True)


def _rerun_cli() -> str | None:
    """The ``rerun`` command of this rerun-sdk (next to the interpreter), else on PATH."""
    import shutil
    import sys

    exe = Path(sys.executable).parent / "rerun"
    return str(exe) if exe.exists() else shutil.which("rerun")


def optimize_rrd(path: Path, *, max_bytes: int = OPTIMIZE_MAX_BYTES, timeout_s: float = 60.0) -> bool:
    """Merge a closed recording's chunks with ``rerun rrd optimize`` (in place, atomically); True when done.

    Skipped (False, the file as written) above ``max_bytes``, without the ``rerun`` CLI of rerun-sdk, or
    when the tool fails: the recording is valid either way, only slower to load.
    """
    import subprocess

    path = Path(path)
    if not path.exists() or path.stat().st_size > max_bytes:
        return False
    cli = _rerun_cli()
    if cli is None:
        log.warning("%s: no rerun CLI to merge its chunks (the recording is valid, slower to load)", path)
        return False
    tmp = path.with_name(f".{path.name}.optimized")
    try:
        proc = subprocess.run([cli, "rrd", "optimize", str(path), "-o", str(tmp)], capture_output=True, text=True,
                              timeout=timeout_s, stdin=subprocess.DEVNULL)  # fmt: skip
        if proc.returncode != 0 or not tmp.exists() or tmp.stat().st_size == 0:
            log.warning("%s: rerun rrd optimize failed (%s): kept as written", path,
                        (proc.stderr.strip().splitlines() or ["no message"])[-1])  # fmt: skip
            return False
        tmp.replace(path)
        return True
    except (OSError, subprocess.TimeoutExpired) as err:
        log.warning("%s: rerun rrd optimize failed (%s): kept as written", path, err)
        return False
    finally:
        tmp.unlink(missing_ok=True)


def _description(scene: Scene) -> str:
    """The run description shown in the viewer (markdown)."""
    unc = f"{scene.uncaging_time_s:g} s" if scene.uncaging_time_s is not None else "found from the data"
    lines = [
        f"# {scene.name}", "", scene.description or "(no description)", "",
        f"- source: {scene.source.kind}; boundary: {scene.boundary.kind}",
        f"- pixel size {scene.pixel_size_um:g} µm, frame interval "
        + (f"{scene.interval_s:g} s" if scene.interval_s is not None else "from the file"),
        f"- uncaging: {unc}; PIV preset {scene.piv.preset}",
        f"- arrows: valid PIV vectors × {ARROW_SCALE:g} (displacement per frame pair); faint: rejected",
        "- maps: blue = contraction, red = dilation, fixed range in each view's name",
        "- signs as measured: contraction is negative strain",
    ]  # fmt: skip
    return "\n".join(lines)


def read_rrd(path: str | Path) -> dict[str, Any]:
    """Summarise ``run.rrd``: rows per entity, the scalar series, the text log.

    Returns
    -------
    dict
        ``recording_id``, ``rows`` (entity path -> number of rows),
        ``scalars`` (entity path -> {frame: value}), ``text`` (entity path ->
        list of texts), ``timelines`` (entity path -> timeline names).
    """
    reader = RrdReader(str(path))
    recs = reader.recordings()
    rows: dict[str, int] = defaultdict(int)
    scalars: dict[str, dict[int, float]] = defaultdict(dict)
    text: dict[str, list[str]] = defaultdict(list)
    timelines: dict[str, set[str]] = defaultdict(set)
    image_shapes: dict[str, list[tuple[int, int]]] = defaultdict(list)
    durations: dict[str, dict[int, float]] = defaultdict(dict)
    for chunk in reader.stream():
        path_ = chunk.entity_path
        rows[path_] += chunk.num_rows
        timelines[path_].update(chunk.timeline_names)
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "Scalars:scalars" in names and "frame" in names:
            frames = batch.column("frame").to_pylist()
            values = batch.column("Scalars:scalars").to_pylist()
            for fr, val in zip(frames, values, strict=True):
                scalars[path_][int(fr)] = float(val[0]) if val else float("nan")
        if "Image:format" in names:
            for fmt in batch.column("Image:format").to_pylist():
                if fmt:
                    image_shapes[path_].append((int(fmt[0]["height"]), int(fmt[0]["width"])))
        if "time_since_uncaging" in names and "frame" in names:
            for fr, dt in zip(
                batch.column("frame").to_pylist(), batch.column("time_since_uncaging").to_pylist(), strict=True
            ):
                if fr is not None and dt is not None:
                    durations[path_][int(fr)] = dt.total_seconds()
        if "TextLog:text" in names:
            text[path_].extend(
                str(t[0]) if isinstance(t, list) else str(t) for t in batch.column("TextLog:text").to_pylist()
            )
    return {
        "recording_id": recs[0].recording_id if recs else None,
        "rows": dict(rows),
        "scalars": {k: dict(sorted(v.items())) for k, v in scalars.items()},
        "text": dict(text),
        "timelines": {k: sorted(v) for k, v in timelines.items()},
        "image_shapes": dict(image_shapes),
        "time_since_uncaging_s": {k: dict(sorted(v.items())) for k, v in durations.items()},
        "n_blueprints": len(reader.blueprints()),
    }
