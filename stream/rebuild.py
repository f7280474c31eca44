"""Rebuild a resumed run's state from its prepared ``run.h5``: the replay and the source's start point.

Step 4 of a resume (`gelstream.stream.resume`): `rebuild` replays the kept frames and fields through a
fresh `AnalysisCore` (the aggregator's own clock and `OnlineAnalysis`), in the recorded order, so the
resumed aggregator continues with the state the dead one had; the replayed metrics are compared with
the stored ones. `resume_aggregator` is the aggregator's resume mode (sinks reopened, state adopted).

The source continues from `resume_point`: the last kept frame is the earlier frame of the next pair
(taken from ``/frames/image``, so the pair is the one an uninterrupted run would analyse) and the next
seq (a block start).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gelstream.analysis.events import Event
from gelstream.analysis.vectorfield import VectorField

from .analysis_core import AnalysisCore, Step
from .frame import Frame
from .run_prefix import Recorded, check_resumable, inspect_run, open_recorded, prepare_resume, set_aside
from .scene import Scene

log = logging.getLogger("gelstream.stream.resume")


@dataclass(frozen=True)
class ResumePoint:
    """Where the source continues.

    Attributes
    ----------
    prev : Frame or None
        The last kept frame (image from ``/frames/image``, source time): the earlier frame of the
        next pair; None when nothing was kept (the run starts over).
    next_seq : int
        Seq of the first message after the resume.
    predictor : VectorField or None
        The last kept pair's field when that pair ends at ``prev`` (the seed an uninterrupted run
        gives the next pair).
    """

    prev: Frame | None
    next_seq: int
    predictor: VectorField | None = None

    def skip(self, frame: Frame) -> bool:
        """Whether a frame of the source is already recorded (index at or before ``prev``)."""
        return self.prev is not None and frame.index <= self.prev.index


def _field(f: h5py.File, row: int) -> VectorField:
    return VectorField(x=f["piv/x"][()].astype(np.float32), y=f["piv/y"][()].astype(np.float32),
                       u=f["piv/u"][row], v=f["piv/v"][row], valid=f["piv/valid"][row],
                       quality=f["piv/quality"][row])


def resume_point(rec: Recorded) -> ResumePoint:
    """The `ResumePoint` of a prepared file."""
    if not rec.frame_rows:
        return ResumePoint(prev=None, next_seq=0)
    origin = rec.time_origin_s or 0.0
    with open_recorded(rec.path) as f:
        k = rec.frame_rows - 1
        stored_t = float(f["frames/image_time_s"][k])
        sig = float(f["frames/uncaging_signal"][k])
        prev = Frame(index=int(rec.frame_index[k]), time_s=stored_t + origin, image=f["frames/image"][k],
                     uncaging_signal=sig if np.isfinite(sig) else None)
        pred = _field(f, rec.pair_rows - 1) if rec.is_pair[k] and rec.pair_rows else None
    return ResumePoint(prev=prev, next_seq=rec.next_seq, predictor=pred)


def save_resume_point(point: ResumePoint, path: str | Path) -> Path:
    """Write a `ResumePoint` to ``path`` (.npz) for a source stage (`load_resume_point`)."""
    arrays: dict[str, Any] = {"next_seq": np.int64(point.next_seq)}
    if point.prev is not None:
        p = point.prev
        arrays.update(prev_image=p.image, prev_index=np.int64(p.index), prev_time_s=np.float64(p.time_s),
                      prev_signal=np.float64(np.nan if p.uncaging_signal is None else p.uncaging_signal))
    if point.predictor is not None:
        q = point.predictor
        arrays.update(pred_x=q.x, pred_y=q.y, pred_u=q.u, pred_v=q.v, pred_valid=q.valid, pred_quality=q.quality)
    path = Path(path)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def load_resume_point(path: str | Path, *, block_pairs: int = 1) -> ResumePoint:
    """Read a `ResumePoint` written by `save_resume_point`, or make it from a run's ``run.h5`` (.h5).

    Given a run.h5 (a source started alone, e.g. on another host, next to ``gelstream aggregator
    --resume``), the point is the one the aggregator resumes at: the kept prefix cut to whole
    blocks of ``block_pairs``.
    """
    if Path(path).suffix in (".h5", ".hdf5"):
        return resume_point(inspect_run(path).cut_to_block(block_pairs))
    with np.load(Path(path)) as z:
        prev = pred = None
        if "prev_image" in z:
            sig = float(z["prev_signal"])
            prev = Frame(index=int(z["prev_index"]), time_s=float(z["prev_time_s"]), image=z["prev_image"],
                         uncaging_signal=sig if np.isfinite(sig) else None)
        if "pred_u" in z:
            pred = VectorField(x=z["pred_x"], y=z["pred_y"], u=z["pred_u"], v=z["pred_v"], valid=z["pred_valid"],
                               quality=z["pred_quality"])
        return ResumePoint(prev=prev, next_seq=int(z["next_seq"]), predictor=pred)


# --- the analysis state, rebuilt ---------------------------------------------------------------------
@dataclass
class Rebuilt:
    """The aggregator's state after replaying the kept prefix.

    Attributes
    ----------
    core : AnalysisCore
        Clock and online analysis, as the dead aggregator left them.
    events : list[Event]
        Every event the replay emitted, in order (the stored ``/events`` rows are the first
        ``stored_events`` of them).
    stored_events : int
        Events already in the file.
    event_mismatches : int
        Stored events whose kind or frame differs from the replayed one.
    metrics : list[dict]
        The replayed metrics of every kept pair.
    metric_max_abs_diff : dict[str, float]
        Per metric, the largest difference between replayed and stored values (NaN-equal; inf when a
        value is NaN on one side only).
    errors : int
        Steps whose frame checks or metrics raised.
    """

    core: AnalysisCore
    events: list[Event] = field(default_factory=list)
    stored_events: int = 0
    event_mismatches: int = 0
    metrics: list[dict[str, float]] = field(default_factory=list)
    metric_max_abs_diff: dict[str, float] = field(default_factory=dict)
    errors: int = 0

    @property
    def missing_events(self) -> list[Event]:
        """Events the replay emitted that the file lacks (written after the last flush before the kill)."""
        return self.events[self.stored_events:]


@dataclass(frozen=True)
class ReplayedMessage:
    """One kept message, as the replay gives it to sinks (`rebuild`'s ``on_step``)."""

    frame: Frame
    step: Step
    field: VectorField | None


def replay(rec: Recorded, scene: Scene, *, interval_s: float,
           core: AnalysisCore | None = None) -> Iterator[ReplayedMessage]:
    """Feed the kept frames and fields to ``core`` in the recorded order; yield each step.

    Times given to the clock are the source's (stored time + ``/frames/time_origin_s``), as
    the live aggregator gave them.
    """
    core = core if core is not None else AnalysisCore(scene, interval_s=interval_s)
    origin = rec.time_origin_s or 0.0
    with open_recorded(rec.path) as f:
        k = rec.frame_rows
        times = f["frames/image_time_s"][:k]
        signals = f["frames/uncaging_signal"][:k]
        images = f["frames/image"]
        x = f["piv/x"][()].astype(np.float32) if rec.pair_rows else None
        y = f["piv/y"][()].astype(np.float32) if rec.pair_rows else None
        pair = 0
        for row in range(k):
            image = images[row]
            sig = float(signals[row])
            fld = None
            if rec.is_pair[row]:
                fld = VectorField(x=x, y=y, u=f["piv/u"][pair], v=f["piv/v"][pair], valid=f["piv/valid"][pair],
                                  quality=f["piv/quality"][pair])
                pair += 1
            source_t = float(times[row]) + origin
            step = core.step(index=int(rec.frame_index[row]), source_time_s=source_t,
                             uncaging_signal=sig if np.isfinite(sig) else None, image=image, field=fld)
            frame = Frame(index=int(rec.frame_index[row]), time_s=step.time_s, image=image,
                          uncaging_signal=sig if np.isfinite(sig) else None)
            yield ReplayedMessage(frame=frame, step=step, field=fld)


def _diff(a: float, b: float) -> float:
    if np.isnan(a) and np.isnan(b):
        return 0.0
    if np.isnan(a) or np.isnan(b):
        return float("inf")
    return abs(a - b)


def rebuild(rec: Recorded, scene: Scene, *, interval_s: float,
            on_step: Callable[[ReplayedMessage], None] | None = None) -> Rebuilt:
    """Replay the kept prefix (see `replay`) and compare what it gives with what the file holds.

    Parameters
    ----------
    rec : Recorded
        A prepared file (`prepare_resume`).
    scene : Scene
        The run's scene.
    interval_s : float
        The source's frame interval, s (the run start's).
    on_step : callable, optional
        Called with every replayed message (to rebuild another sink's view, e.g. run.rrd).

    Returns
    -------
    Rebuilt
    """
    core = AnalysisCore(scene, interval_s=interval_s)
    out = Rebuilt(core=core)
    with open_recorded(rec.path) as f:
        stored = {name: f[f"metrics/{name}"][: rec.pair_rows] for name in f["metrics"]} if "metrics" in f else {}
        ev = f["events"][: rec.event_rows] if "events" in f else []
    pair = 0
    for msg in replay(rec, scene, interval_s=interval_s, core=core):
        s = msg.step
        if s.error:
            out.errors += 1
            log.warning("resume replay, frame %d: %s", msg.frame.index, s.error)
        if s.uncaging is not None:  # times so far were the source's: now since uncaging, as the sinks shift them
            out.events = [replace(e, time_s=e.time_s - s.offset_s) for e in out.events]
            out.events.append(s.uncaging)
        if s.update is not None:
            out.metrics.append(dict(s.update.metrics))
            for name, value in s.update.metrics.items():
                if name in stored and pair < stored[name].shape[0]:
                    d = _diff(float(value), float(stored[name][pair]))
                    out.metric_max_abs_diff[name] = max(out.metric_max_abs_diff.get(name, 0.0), d)
            out.events += s.events
        if msg.field is not None:
            pair += 1
        if on_step is not None:
            on_step(msg)
    out.stored_events = min(len(ev), len(out.events))
    for row, e in zip(ev, out.events, strict=False):
        if row["kind"].decode() != e.kind or int(row["frame"]) != int(e.frame):
            out.event_mismatches += 1
    if out.event_mismatches:
        log.warning("resume replay: %d stored event(s) differ from the replayed ones (stored kept)",
                    out.event_mismatches)
    worst = max(out.metric_max_abs_diff.values(), default=0.0)
    log.info("resume replay: %d frame(s), %d pair(s) replayed; largest metric difference from the file %.3g",
             rec.frame_rows, pair, worst)
    return out


# --- the aggregator, resumed -------------------------------------------------------------------------
def resume_aggregator(agg: Any, start: Any) -> Rebuilt:
    """Open the sinks of a resumed run and give ``agg`` the state its predecessor had.

    ``agg`` is a `gelstream.stream.aggregator.Aggregator` whose run start ``start`` has just
    arrived (from the resumed source). ``run.h5`` is prepared if the supervisor has not done it;
    the other sinks (run.rrd, set aside first) get the replayed frames, results and events, so
    they show the whole run; run.h5 gets only the events it lacks.
    """
    from gelstream.stream.results import PairResult
    from gelstream.stream.scene import scene_from_dict
    from gelstream.stream.sinks import HDF5_NAME, RERUN_NAME, open_sinks
    from gelstream.stream.sinks.hdf5_sink import BLOCK_ROWS, Hdf5Sink

    agg.start = start
    agg.scene = scene = scene_from_dict(start.scene, origin=f"run_start {start.run_id}")
    h5 = Path(agg.out_dir) / HDF5_NAME
    rec = inspect_run(h5)
    check_resumable(rec, scene)
    rec = rec.cut_to_block(getattr(scene.stream, "block_pairs", 1))
    if rec.flagged or any(rec.dropped.values()):
        rec = prepare_resume(rec, run_id=start.run_id)
    if scene.outputs.rerun:
        set_aside(Path(agg.out_dir) / RERUN_NAME)
    others = open_sinks(agg.out_dir, scene.model_copy(update={"outputs": scene.outputs.model_copy(
        update={"hdf5": False})}), run_id=start.run_id, versions=start.versions, overwrite=False,
        has_truth=start.has_truth, frame_shape=tuple(start.shape), frame_dtype=start.dtype)

    def feed(msg: ReplayedMessage) -> None:
        step = msg.step
        for sink in others:
            if step.uncaging is not None and hasattr(sink, "set_time_origin"):
                sink.set_time_origin(step.offset_s)
            if step.uncaging is not None:
                sink.write_event(step.uncaging)
            sink.write_frame(msg.frame)
            if step.update is not None and msg.field is not None:
                sink.write_result(PairResult(index=msg.frame.index, time_s=step.time_s, field=msg.field,
                                             metrics=dict(step.update.metrics), maps=dict(step.update.maps)))
                for ev in step.events:
                    sink.write_event(ev)

    try:
        rebuilt = rebuild(rec, scene, interval_s=start.interval_s, on_step=feed if others else None)
        hdf5 = Hdf5Sink.reopen(h5, scene, has_truth=start.has_truth, block_rows=BLOCK_ROWS)
    except BaseException:
        for sink in others:
            sink.close({"reason": "error", "detail": "the resume failed"})
        raise
    for ev in rebuilt.missing_events:
        hdf5.write_event(ev)
    agg.sinks = [hdf5, *others]
    agg.online, agg.clock = rebuilt.core.online, rebuilt.core.clock
    agg.next_seq = rec.next_seq
    agg.seen = set(range(rec.next_seq))
    for ev in rebuilt.events:
        agg.events.append({"kind": ev.kind, "frame": int(ev.frame), "emitted_frame": int(ev.emitted_frame)
                           if ev.emitted_frame is not None else -1, "time_s": float(ev.time_s),
                           "confidence": float(ev.confidence), "detail": ev.detail})
    agg.metrics_log += [{k: (float(v) if np.isfinite(v) else None) for k, v in m.items()} for m in rebuilt.metrics]
    kept = [float(m["hencky_areal"]) for m in rebuilt.metrics if np.isfinite(m.get("hencky_areal", np.nan))]
    agg.hencky_sum = [sum(kept), len(kept)]  # the summary's whole-run mean (metrics_log keeps the last pairs only)
    agg.counts["frames_recorded"] += rec.frame_rows
    agg.counts["results"] += rec.pair_rows
    agg.counts["resume_frames_kept"] += rec.frame_rows
    agg.counts["resume_pairs_kept"] += rec.pair_rows
    agg.counts["resume_events_written"] += len(rebuilt.missing_events)
    agg.counts["resume_event_mismatches"] += rebuilt.event_mismatches
    agg.counts["resume_replay_errors"] += rebuilt.errors
    worst = max(rebuilt.metric_max_abs_diff.values(), default=0.0)
    log.info("resumed %s at seq %d (after frame %s): %d pair(s) replayed, largest metric difference %.3g",
             h5, rec.next_seq, rec.last_frame, rec.pair_rows, worst)
    return rebuilt
