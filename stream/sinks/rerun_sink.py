"""``run.rrd``: a rerun recording of the run for looking at it (HDF5 is the archive).

Entity paths mirror the pipeline:

- ``camera/image``: the frame, block-averaged by ``outputs.rerun_image_downsample``
  (its pixel grid is the downsampled one);
- ``camera/image/piv``: the PIV vectors as ``Arrows2D`` in that grid, lengths
  multiplied by `ARROW_SCALE` so that sub-pixel motion is visible;
- ``strain/<name>``: per-pair maps (``PairResult.maps``) as images (maps of
  the frame's shape downsampled like the frame; masks as 0/255);
- ``metrics/<name>``: every scalar metric as ``Scalars``;
- ``events``: detected events as ``TextLog``.

Timelines: ``frame`` (sequence, the frame index) and ``time_since_uncaging``
(duration, s). The blueprint (image with arrows, metric time series, event
log) is built in code (`blueprint`). ``outputs.rerun_serve`` also serves the
recording to a live viewer over gRPC, bound to 127.0.0.1 only
(``rerun+http://127.0.0.1:PORT/proxy``). This sink never spawns the viewer;
the ``rerun`` viewer application records usage analytics unless ``rerun
analytics disable`` has been run (DESIGN §7).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from gelstream.analysis.events import Event
from gelstream.stream.frame import Frame
from gelstream.stream.results import PairResult
from gelstream.stream.scene import Scene
from gelstream.stream.sinks.base import claim_output, metric_value

log = logging.getLogger(__name__)

ARROW_SCALE = 10.0
APPLICATION_ID = "gelstream"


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
    blocks = img[:h, :w].astype(np.float32).reshape(h // factor, factor, w // factor, factor)
    mean = blocks.mean(axis=(1, 3))
    return np.rint(mean).astype(img.dtype) if img.dtype.kind in "ui" else mean


def blueprint() -> rrb.Blueprint:
    """The default layout: frame with PIV arrows, metric time series, event log, strain maps."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="frame + PIV", origin="camera/image"),
                rrb.Spatial2DView(name="strain maps", origin="strain"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="metrics", origin="metrics"),
                rrb.TextLogView(name="events", origin="events"),
                row_shares=[3, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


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
    """

    def __init__(self, path: Path, scene: Scene, *, run_id: str, overwrite: bool) -> None:
        self.path = claim_output(Path(path), overwrite=overwrite)
        self.downsample = scene.outputs.rerun_image_downsample
        self.counts: dict[str, int] = {"frames": 0, "results": 0, "events": 0}
        self._closed = False
        self._frame_shape: tuple[int, ...] | None = None
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=run_id)
        sinks: list[Any] = [rr.FileSink(str(self.path))]
        self.server_uri: str | None = None
        if scene.outputs.rerun_serve:
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=scene.outputs.rerun_serve_port)
            self.server_uri = server.uri
            sinks.append(server)
            log.info("rerun live viewer: rerun --connect %s", self.server_uri)
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.rec.log("description", rr.TextDocument(f"{scene.name}: {scene.description}"), static=True)

    def _time(self, index: int, time_s: float) -> None:
        self.rec.set_time("frame", sequence=int(index))
        self.rec.set_time("time_since_uncaging", duration=float(time_s))

    def write_frame(self, frame: Frame) -> None:
        """Log the downsampled frame at ``camera/image`` and its uncaging signal at ``metrics/uncaging_signal``."""
        if self._closed:
            return
        self._time(frame.index, frame.time_s)
        self._frame_shape = tuple(np.shape(frame.image))
        self.rec.log("camera/image", rr.Image(downsample(frame.image, self.downsample)))
        if frame.uncaging_signal is not None and np.isfinite(frame.uncaging_signal):
            self.rec.log("metrics/uncaging_signal", rr.Scalars(float(frame.uncaging_signal)))
        self.counts["frames"] += 1

    def write_result(self, result: PairResult) -> None:
        """Log the PIV arrows, the maps and every metric of one pair."""
        if self._closed:
            return
        r, k = result, float(self.downsample)
        self._time(r.index, r.time_s)
        fld = r.field
        xx, yy = np.meshgrid(np.asarray(fld.x, np.float32), np.asarray(fld.y, np.float32))
        ok = np.isfinite(fld.u) & np.isfinite(fld.v)
        origins = np.c_[xx[ok], yy[ok]] / k
        vectors = np.c_[fld.u[ok], fld.v[ok]].astype(np.float32) * (ARROW_SCALE / k)
        colors = np.where(fld.valid[ok][:, None], [[80, 220, 80]], [[230, 120, 40]]).astype(np.uint8)
        self.rec.log("camera/image/piv", rr.Arrows2D(origins=origins, vectors=vectors, colors=colors))
        for name, arr in r.maps.items():
            arr = np.asarray(arr)
            if arr.dtype == np.bool_:
                arr = arr.astype(np.uint8) * 255
            if arr.shape == self._frame_shape:  # a full-resolution map: onto the logged image's grid
                arr = downsample(arr, self.downsample)
            self.rec.log(f"strain/{name}", rr.Image(arr if arr.dtype == np.uint8 else arr.astype(np.float32)))
        for name, raw in r.metrics.items():
            try:
                value = metric_value(raw)
            except TypeError:
                continue  # counted by the HDF5 sink, the archive
            self.rec.log(f"metrics/{name}", rr.Scalars(value))
        if "mean_areal_hencky" in r.truth:
            self.rec.log("metrics/truth_mean_areal_hencky", rr.Scalars(float(r.truth["mean_areal_hencky"])))
        self.counts["results"] += 1

    def write_event(self, event: Event) -> None:
        """Log one event line at ``events``."""
        if self._closed:
            return
        self._time(event.frame, event.time_s)
        text = f"{event.kind} at frame {event.frame} (t={event.time_s:.3g} s, confidence {event.confidence:.2f})"
        if event.detail:
            text += f": {event.detail}"
        self.rec.log("events", rr.TextLog(text, level="WARN" if "rupture" in event.kind else "INFO"))
        self.counts["events"] += 1

    def close(self, run_stop: dict[str, Any]) -> None:
        """Log the run-stop summary, flush and end the recording (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            reason = run_stop.get("reason", "")
            self.rec.log("events", rr.TextLog(f"run stopped: {reason}", level="INFO"))
            self.rec.flush(timeout_sec=30.0)
        finally:
            self.rec.disconnect()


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
