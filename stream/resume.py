"""Resume a run from what its ``run.h5`` holds, after its aggregator (or its source) died.

A run whose writer was killed (``kill -9``) leaves ``run.h5`` readable in SWMR
mode but still flagged "open for write", so HDF5 refuses to open it for
writing (the ``h5clear -s`` case). Resuming takes four steps, none of which
depends on the stream's transport:

1. `inspect_run` reads the file (SWMR read when the flag is set) and finds the
   shortest consistent prefix: the frame rows (``/frames/image``,
   ``image_index``, ``image_time_s``, ``uncaging_signal``,
   ``uncaging_signal_index``) present in every frame dataset with matching
   indices, the pair rows (``/frames/index`` grows last: a row there is in every
   per-pair dataset), up to the frame of the last complete pair (a frame row
   after it could be a pair whose result was not yet written), and the events
   emitted by then.
2. `check_resumable` refuses a scene that differs from the recorded one
   (naming every differing field) or a run that has nothing to resume.
3. `prepare_resume` makes the file writable again and cuts the partial rows: a
   flagged file is copied object by object by HDF5 itself (`h5py.Group.copy`,
   chunks as stored) into a clean file that replaces it; a cleanly closed one
   is opened for writing directly. ``/offline`` and the close-time attributes
   are removed (they are written again at the end) and ``resume_history``
   (JSON) says what was kept and dropped. ``run.rrd`` is set aside, never
   overwritten.
4. `rebuild` replays the kept frames and fields through a fresh
   `AnalysisCore` (the aggregator's own clock and `OnlineAnalysis`), in the
   recorded order, so the resumed aggregator continues with the state the dead
   one had; the replayed metrics are compared with the stored ones.

The source continues from `resume_point`: the last kept frame is the earlier
frame of the next pair (taken from ``/frames/image``, so the pair is the one
an uninterrupted run would analyse), the next seq, and the last pair's field
(the predictor an uninterrupted run would seed the next pair with).
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gelstream.analysis.events import Event
from gelstream.analysis.vectorfield import VectorField
from gelstream.errors import ConfigError

from .analysis_core import AnalysisCore, Step
from .frame import Frame
from .scene import Scene

log = logging.getLogger(__name__)

LIBVER = ("v110", "v110")
FRAME_SERIES = ("frames/image", "frames/image_index", "frames/image_time_s", "frames/uncaging_signal",
                "frames/uncaging_signal_index")
"""Datasets with one row per frame the aggregator recorded, in the order it took them."""
PAIR_FIXED = ("frames/index", "frames/time_s", "piv/u", "piv/v", "piv/valid", "piv/quality",
              # hdf5_sink.PIV_DEVIATIONS (schema 3)
              "piv/predictor_used", "piv/predictor_rejected", "piv/seed_used", "piv/seed_rejected")
PAIR_GROUPS = ("metrics", "maps", "truth")
"""Every dataset in these groups has one row per pair."""
TIME_ORIGIN = "frames/time_origin_s"
"""Scalar dataset: the source time of t = 0 (the uncaging offset found from the data; 0 before)."""
CLOSE_ATTRS = ("run_stop", "sink_counts", "uncaging_frame")
"""Root attributes written when the sink closes (removed on resume, written again at the end)."""
SCALE_ATTRS = ("DIMENSION_LIST", "REFERENCE_LIST", "CLASS", "NAME")
IGNORED_SCENE_FIELDS = ("name", "description", "stream", "source.pacing", "source.speed_factor", "outputs.rerun",
                        "outputs.rerun_image_downsample", "outputs.rerun_serve", "outputs.rerun_serve_port")
"""Scene fields that do not change what run.h5 holds: they may differ between the run and its resume."""


class ResumeError(ConfigError):
    """The run cannot be resumed as asked (the message says why and what to do)."""


@dataclass(frozen=True)
class Recorded:
    """What a ``run.h5`` holds, and the consistent prefix a resume keeps.

    Attributes
    ----------
    path : Path
        The file.
    attrs : dict
        Root attributes (``scene``, ``run_stop``, ... JSON decoded).
    flagged : bool
        Still flagged open for writing (its writer was killed).
    frame_index : numpy.ndarray
        Frame index of every kept frame row, in the order recorded.
    is_pair : numpy.ndarray
        Per kept frame row: it was a pair (its result is a row of ``/frames/index``).
    pair_rows : int
        Pair rows kept.
    event_rows : int
        ``/events`` rows kept.
    found : dict[str, int]
        Rows in the file before cutting: ``frames``, ``pairs``, ``events``.
    time_origin_s : float or None
        Source time of t = 0 (``/frames/time_origin_s``; None when the file has none).
    """

    path: Path
    attrs: dict[str, Any]
    flagged: bool
    frame_index: np.ndarray
    is_pair: np.ndarray
    pair_rows: int
    event_rows: int
    found: dict[str, int]
    time_origin_s: float | None
    event_at: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def frame_rows(self) -> int:
        """Frame rows kept (= messages the aggregator had processed)."""
        return int(self.frame_index.size)

    @property
    def next_seq(self) -> int:
        """The seq of the first message after the resume."""
        return self.frame_rows

    @property
    def last_frame(self) -> int | None:
        """Index of the last kept frame (the earlier frame of the next pair); None when nothing is kept."""
        return int(self.frame_index[-1]) if self.frame_index.size else None

    @property
    def scene(self) -> dict[str, Any]:
        """The recorded scene (JSON)."""
        return dict(self.attrs.get("scene") or {})

    @property
    def run_stop(self) -> dict[str, Any] | None:
        """The run-stop document when the run was closed, else None."""
        rs = self.attrs.get("run_stop")
        return dict(rs) if rs else None

    def cut_to(self, rows: int) -> Recorded:
        """The same file with only its first ``rows`` frame rows kept (and the pairs and events up to them)."""
        rows = max(0, min(int(rows), self.frame_rows))
        last = int(self.frame_index[rows - 1]) if rows else -1
        events = int(np.searchsorted(np.maximum.accumulate(self.event_at), last, side="right")) \
            if self.event_at.size else 0
        return replace(self, frame_index=self.frame_index[:rows], is_pair=self.is_pair[:rows],
                       pair_rows=int(self.is_pair[:rows].sum()), event_rows=min(events, self.event_rows))

    def cut_to_block(self, block_pairs: int) -> Recorded:
        """Keep whole blocks of pairs, ending with a pair: the resume restarts at the first pair of a block.

        Pairs are dealt in blocks of ``block_pairs`` consecutive seqs (``1 + k*B .. (k+1)*B``), the
        first of each without predictor, so a resume at a block's first pair gives the fields an
        uninterrupted run gives. Seq = frame row (seq 0 is the first frame, alone). Frame rows after
        the last kept pair are cut too (their pairs are analysed again).
        """
        b = max(1, int(block_pairs))
        rec = self
        while True:
            k = rec.frame_rows
            k = 1 + b * ((k - 1) // b) if k >= 1 else 0
            pairs = np.flatnonzero(rec.is_pair[:k])
            k = int(pairs[-1]) + 1 if pairs.size else min(k, 1)
            if k == rec.frame_rows:
                return rec
            rec = rec.cut_to(k)

    @property
    def dropped(self) -> dict[str, int]:
        """Rows the resume cuts: ``frames``, ``pairs``, ``events``."""
        kept = {"frames": self.frame_rows, "pairs": self.pair_rows, "events": self.event_rows}
        return {k: self.found[k] - kept[k] for k in kept}


def open_recorded(path: str | Path) -> h5py.File:
    """Open ``run.h5`` read-only, in SWMR read mode when its writer died (no ``h5clear`` needed).

    Raises
    ------
    ResumeError
        The file does not exist or is not HDF5.
    """
    path = Path(path)
    if not path.exists():
        raise ResumeError(f"--resume: {path} does not exist: nothing to resume; run without --resume")
    try:
        return h5py.File(path, "r", libver="latest")
    except OSError as err:
        if "already open for write" not in str(err):
            raise ResumeError(f"--resume: {path} is not readable HDF5 ({err}): give the --out folder of a "
                              "gelstream run") from None
    return h5py.File(path, "r", libver="latest", swmr=True)


def _attrs(f: h5py.File) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in f.attrs.items():
        if isinstance(value, bytes):
            value = value.decode()
        if isinstance(value, str) and key in ("scene", "versions", "run_stop", "sink_counts", "piv_settings",
                                              "piv_settings_used", "resume_history"):
            try:
                value = json.loads(value)
            except ValueError:
                pass
        out[key] = value.item() if isinstance(value, np.generic) else value
    return out


def pair_datasets(f: h5py.File) -> list[str]:
    """Names of the datasets with one row per pair."""
    names = [n for n in PAIR_FIXED if n in f]
    for group in PAIR_GROUPS:
        if group in f:
            names += [f"{group}/{k}" for k, v in f[group].items() if isinstance(v, h5py.Dataset) and v.ndim >= 1]
    return names


def _is_flagged(path: Path) -> bool:
    try:
        h5py.File(path, "r", libver="latest").close()
    except OSError as err:
        return "already open for write" in str(err)
    return False


def inspect_run(path: str | Path) -> Recorded:
    """Read ``run.h5`` and find the consistent prefix a resume keeps (see the module docstring).

    Parameters
    ----------
    path : str or Path
        The ``run.h5`` of the run to resume.

    Returns
    -------
    Recorded
    """
    path = Path(path)
    flagged = _is_flagged(path) if path.exists() else False
    with open_recorded(path) as f:
        attrs = _attrs(f)
        present = [n for n in FRAME_SERIES if n in f]
        n = min((f[name].shape[0] for name in present), default=0)
        if "frames/image" not in f:
            n = 0  # no recorded frames: no state can be rebuilt (check_resumable says so)
        img_index = f["frames/image_index"][:n] if n else np.zeros(0, np.int64)
        sig_index = f["frames/uncaging_signal_index"][:n] if n else np.zeros(0, np.int64)
        agree = img_index == sig_index
        ordered = np.concatenate([[True], np.diff(img_index) > 0]) if n else agree
        bad = np.flatnonzero(~(agree & ordered))
        n = int(bad[0]) if bad.size else n
        frame_index = np.asarray(img_index[:n], np.int64)
        pairs = pair_datasets(f)
        p_found = f["frames/index"].shape[0] if "frames/index" in f else 0
        p = min([p_found, *(f[name].shape[0] for name in pairs)])
        pair_index = np.asarray(f["frames/index"][:p], np.int64)
        rows = np.searchsorted(frame_index, pair_index)
        ok = (rows < n) & (frame_index[np.minimum(rows, max(n - 1, 0))] == pair_index) if n else rows < 0
        ok &= np.concatenate([[True], np.diff(pair_index) > 0]) if p else ok
        bad = np.flatnonzero(~ok)
        p = int(bad[0]) if bad.size else p
        # frame rows after the last pair: a pair whose result was never written (writer killed) or frames
        # no worker analysed (worker_lost): cut, so that the resumed run analyses their pairs
        k = int(rows[p - 1]) + 1 if p else min(n, 1)
        frame_index = frame_index[:k]
        is_pair = np.zeros(k, bool)
        is_pair[rows[:p]] = True
        ev = f["events"][:] if "events" in f else np.zeros(0)
        e_found = int(ev.shape[0])
        last = int(frame_index[-1]) if k else -1
        event_at = np.array([int(row["emitted_frame"]) if "emitted_frame" in ev.dtype.names
                             and row["emitted_frame"] >= 0 else int(row["frame"]) for row in ev], np.int64)
        late = np.flatnonzero(event_at > last)
        e = int(late[0]) if late.size else int(event_at.size)
        origin = float(f[TIME_ORIGIN][()]) if TIME_ORIGIN in f else None
        found = {"frames": int(min((f[name].shape[0] for name in present), default=0)), "pairs": int(p_found),
                 "events": e_found}
    return Recorded(path=path, attrs=attrs, flagged=flagged, frame_index=frame_index, is_pair=is_pair,
                    pair_rows=int(p), event_rows=e, found=found, time_origin_s=origin, event_at=event_at)


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def scene_differences(recorded: dict[str, Any], given: dict[str, Any]) -> list[str]:
    """The fields (dotted names) in which two scenes (JSON) differ, except `IGNORED_SCENE_FIELDS`.

    Each entry reads ``"source.n_frames: recorded 60, given 80"``.
    """
    a, b = _flatten(recorded), _flatten(given)
    out = []
    for key in sorted(set(a) | set(b)):
        if any(key == p or key.startswith(p + ".") for p in IGNORED_SCENE_FIELDS):
            continue
        va, vb = a.get(key, "(absent)"), b.get(key, "(absent)")
        if va != vb:
            out.append(f"{key}: recorded {va!r}, given {vb!r}")
    return out


def check_resumable(rec: Recorded, scene: Scene) -> None:
    """Refuse a resume that cannot continue the recorded run.

    Raises
    ------
    ResumeError
        The scene differs from the recorded one (every differing field is named), the run is
        complete, the file holds no raw frames (``outputs.keep_frames`` was off), or its t = 0 was
        found from the data but the file does not say at which source time.
    """
    where = rec.path
    if not rec.scene:
        raise ResumeError(f"--resume: {where} has no recorded scene: it is not the run.h5 of a gelstream run")
    given = json.loads(scene.model_dump_json())
    diffs = scene_differences(rec.scene, given)
    if diffs:
        shown = "; ".join(diffs[:6]) + (f"; and {len(diffs) - 6} more" if len(diffs) > 6 else "")
        raise ResumeError(f"--resume: the scene differs from the one recorded in {where} ({shown}): resume with "
                          "the recorded scene and recording, or start a new run in another --out folder")
    stop = rec.run_stop
    if stop is not None and stop.get("reason") == "completed" and not stop.get("gaps") and not rec.dropped["frames"]:
        raise ResumeError(f"--resume: the run in {where} is complete (run_stop reason 'completed'): nothing to "
                          "resume; start a new run in another --out folder or pass --overwrite")
    if not scene.outputs.keep_frames:
        raise ResumeError(f"--resume: {where} holds no raw frames (outputs.keep_frames = false): the analysis "
                          "state cannot be rebuilt; start a new run instead")
    if rec.found["frames"] == 0 and rec.found["pairs"] > 0:
        raise ResumeError(f"--resume: {where} has no /frames/image rows: the analysis state cannot be rebuilt")
    if scene.uncaging_method() in ("channel", "flash") and rec.time_origin_s is None:
        raise ResumeError(f"--resume: {where} finds t = 0 from the data but has no {TIME_ORIGIN} (written since "
                          "resume support): start a new run instead")


def check_same_recording(rec: Recorded, scene: Scene) -> None:
    """Refuse a TIFF or synthetic source whose frame at the resume point is not the recorded one.

    The source's frame with the index of the last kept frame (the earlier frame of the next pair)
    is read and compared with ``/frames/image`` (other sources are not re-read here).

    Raises
    ------
    ResumeError
        The frames differ (another recording at the same path, or a changed file).
    """
    if rec.last_frame is None or scene.source.kind not in ("tiff", "synthetic"):
        return
    from gelstream.acquisition import open_source

    source = open_source(scene, pacing="max")
    source.start_index = rec.last_frame
    try:
        frame = next(iter(source), None)
    finally:
        source.close()
    with open_recorded(rec.path) as f:
        stored = f["frames/image"][rec.frame_rows - 1]
    what = getattr(scene.source, "path", "the synthetic source")
    if frame is None or frame.index != rec.last_frame or frame.image.shape != stored.shape \
            or frame.image.dtype != stored.dtype or not np.array_equal(frame.image, stored):
        raise ResumeError(f"--resume: frame {rec.last_frame} of {what} is not the frame {rec.last_frame} recorded in "
                          f"{rec.path}: resume with the recording the run was made from, or start a new run")


def _strip_scales(f: h5py.File) -> None:
    """Remove the dimension-scale attributes (attached again at close; never appended to in SWMR mode)."""
    datasets: list[h5py.Dataset] = []
    f.visititems(lambda _, obj: datasets.append(obj) if isinstance(obj, h5py.Dataset) else None)
    for ds in datasets:
        for key in SCALE_ATTRS:
            if key in ds.attrs and (key != "CLASS" or ds.attrs[key] in (b"DIMENSION_SCALE", "DIMENSION_SCALE")):
                del ds.attrs[key]


def _copy_clean(src_path: Path, dst_path: Path) -> None:
    """Copy every object and attribute of a (flagged) run.h5 into a new, clean file, chunks as stored."""
    with open_recorded(src_path) as src, h5py.File(dst_path, "w", libver=LIBVER) as dst:
        for key, value in src.attrs.items():
            dst.attrs[key] = value
        for name in src:
            src.copy(src[name], dst, name=name, without_attrs=False)


def _cut(f: h5py.File, rec: Recorded) -> None:
    k, p, e = rec.frame_rows, rec.pair_rows, rec.event_rows
    for name in FRAME_SERIES:
        if name in f and f[name].shape[0] != k:
            f[name].resize(k, axis=0)
    for name in pair_datasets(f):
        if f[name].shape[0] != p:
            f[name].resize(p, axis=0)
    if "events" in f and f["events"].shape[0] != e:
        f["events"].resize(e, axis=0)
    if "offline" in f:
        del f["offline"]


def prepare_resume(rec: Recorded, *, run_id: str | None = None) -> Recorded:
    """Make ``run.h5`` writable and cut it to the kept prefix; return the file as it now is.

    A flagged file is copied into ``run.h5.resume-tmp`` (HDF5 copies the chunks as stored) and
    renamed over the original once complete, so a failure leaves the original as it was.

    Returns
    -------
    Recorded
        `inspect_run` of the prepared file (nothing more to cut).
    """
    path = rec.path
    history = rec.attrs.get("resume_history") or []
    entry = {
        "wall_time": time.time(), "previous_end": (rec.run_stop or {}).get("reason", "writer killed (file left open)"),
        "frames_kept": rec.frame_rows, "pairs_kept": rec.pair_rows, "events_kept": rec.event_rows,
        "dropped": rec.dropped, "last_frame": rec.last_frame, "run_id": run_id,
    }
    target = path
    if rec.flagged:
        target = path.with_name(path.name + ".resume-tmp")
        _copy_clean(path, target)
    with h5py.File(target, "r+", libver=LIBVER) as f:
        _cut(f, rec)
        _strip_scales(f)
        for key in CLOSE_ATTRS:
            if key in f.attrs:
                del f.attrs[key]
        f.attrs["resume_history"] = json.dumps([*history, entry], default=str)
        if TIME_ORIGIN not in f and "frames" in f:
            f.create_dataset(TIME_ORIGIN, data=0.0)
    if target != path:
        os.replace(target, path)
    log.info("%s: resuming after frame %s: kept %d frame(s), %d pair(s), %d event(s); cut %s", path,
             rec.last_frame, rec.frame_rows, rec.pair_rows, rec.event_rows, rec.dropped)
    return inspect_run(path)


def set_aside(path: Path) -> Path | None:
    """Rename an output that a resume would replace (``run.rrd``) to ``NAME.before-resume-N``; the new name."""
    path = Path(path)
    if not path.exists():
        return None
    n = 1
    while (new := path.with_name(f"{path.name}.before-resume-{n}")).exists():
        n += 1
    path.rename(new)
    return new


# --- what the source continues from ----------------------------------------------------------------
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
    from gelstream.stream.sinks.hdf5_sink import Hdf5Sink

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
        hdf5 = Hdf5Sink.reopen(h5, scene, has_truth=start.has_truth)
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
