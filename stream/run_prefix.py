"""A recorded run's ``run.h5``, after its aggregator (or its source) died: what is kept, checks, the cut.

Steps 1-3 of a resume (`gelstream.stream.resume`), none of which depends on the stream's transport:

1. `inspect_run` reads the file (SWMR read when it is still flagged "open for write" by a killed writer,
   the ``h5clear -s`` case) and finds the shortest consistent prefix: the frame rows (``/frames/image``,
   ``image_index``, ``image_time_s``, ``uncaging_signal``, ``uncaging_signal_index``) present in every
   frame dataset with matching indices, the pair rows (``/frames/index`` grows last: a row there is in
   every per-pair dataset), up to the frame of the last complete pair, and the events emitted by then.
2. `check_resumable` refuses a scene that differs from the recorded one (naming every differing field)
   or a run that has nothing to resume; `check_same_recording` a different recording.
3. `prepare_resume` makes the file writable again and cuts the partial rows: a flagged file is copied
   object by object by HDF5 itself (`h5py.Group.copy`, chunks as stored) into a clean file that
   replaces it; a cleanly closed one is opened for writing directly. ``/offline`` and the close-time
   attributes are removed (written again at the end) and ``resume_history`` (JSON) says what was kept
   and dropped. ``run.rrd`` is set aside (`set_aside`), never overwritten.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gelstream.errors import ConfigError

from .scene import Scene

log = logging.getLogger("gelstream.stream.resume")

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
