"""The aggregator stage: reorders results by seq, runs the online metrics, writes the sinks.

It binds a PULL (``collect``) that the source and the workers push into, and an
XPUB (``events``) with one ``update`` document per analysed pair for viewers
and progress bars (lossy by design; a new subscriber is welcomed at once with
the ``run_start`` and the latest ``update``, so a late viewer starts with the
current state). Per sequence number it expects exactly
one message: ``frame`` (the first frame, or a frame no worker analysed) or
``result``. It releases them in order: the frame goes to every sink, the
result through `OnlineAnalysis.update` and then to every sink; events go to
the sinks and the PUB. The run ends on the source's run-stop once every
announced seq is in (or ``peer_timeout_s`` later, the rest reported as gaps),
when the source is silent for ``peer_timeout_s``, or on SIGINT/SIGTERM.
Bad messages are logged in one line, counted in the run-stop, and dropped.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from gelstream.analysis.events import Event
from gelstream.analysis.online import OnlineAnalysis
from gelstream.analysis.uncaging import UncagingClock
from gelstream.contract.frame import Frame
from gelstream.contract.results import PairResult
from gelstream.contract.scene import Scene, StreamConfig, scene_from_dict
from gelstream.errors import ProtocolError

from .analysis_core import AnalysisCore
from .codec import FieldResult, event_doc, field_from, frame_from
from .curve import CurveKeys, start_authenticator
from .frame_prep import FramePrep
from .heap_trim import HeapTrim
from .messages import (
    Descriptor,
    FrameHeader,
    Heartbeat,
    Message,
    Received,
    ResultHeader,
    RunStart,
    RunStop,
    Update,
    encode,
)
from .reorder import ReorderBuffer
from .sockets import Endpoints, HandshakeMonitor, LazySocket, Liveness, Ticker, gaps, make_socket
from .stage import MAX_PENDING, StopFlag, count_bad, decode_counted, profiled, stage_logger

log = stage_logger("aggregator")

SUMMARY_PAIRS = 1000
"""The summary's timing medians are over the last this many pairs (per-pair lists would grow with the run)."""
HOLD_ROWS_S = 30.0
"""Longest run.h5 keeps its pair rows back for the rerun recording to open (`Aggregator._hold_rows`) ..."""
HOLD_LEAD_PAIRS = 16
"""... and the most pairs analysed meanwhile (the first update does not wait for rerun; the run does not get
ahead of it either: a recording cut short, e.g. a killed aggregator, has run.rrd beside every pair in run.h5)."""
RELEASE_TURN_S = 0.5
"""Most seconds one loop turn spends analysing pairs (a backlog is worked off over several turns, so the
source keeps hearing the aggregator's confirmations and heartbeats)."""
INTERRUPT_DRAIN_S = 1.5
"""After SIGINT/SIGTERM, how long the aggregator still takes messages in flight before closing, s."""


def _finite_or_none(d: dict[str, Any]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for k, v in d.items():
        try:
            f = float(v)
        except (TypeError, ValueError):
            continue
        out[k] = f if np.isfinite(f) else None
    return out


class Aggregator:
    """State of one run at the aggregator: sinks, the `ReorderBuffer`, the online analysis, counters."""

    def __init__(self, *, out_dir: Path, overwrite: bool, expected_run_id: str | None = None,
                 resume: bool = False) -> None:
        self.out_dir = Path(out_dir)
        self.overwrite = overwrite
        self.resume = resume  # continue the run.h5 in out_dir (gelstream.stream.resume)
        self.expected_run_id = expected_run_id
        self.start: RunStart | None = None
        self.scene: Scene | None = None
        self.sinks: list[Any] = []
        self._opening: list[Any] = []  # `threading.Event` of each sink opening in its own thread (rerun)
        self._hold_rows_until: float | None = None
        self.core: AnalysisCore | None = None  # t = 0 and the online metrics, one seq at a time in order
        self.buffer: ReorderBuffer[tuple[FrameHeader, Frame], FieldResult] = ReorderBuffer(max_pending=MAX_PENDING)
        self.early: list[Message] = []
        self.counts: Counter = Counter()
        self.stop_doc: RunStop | None = None
        self.events: list[dict[str, Any]] = []
        # the last pairs only (the summary's medians and final metrics): memory stays flat over a long run
        self.metrics_log: deque[dict[str, float | None]] = deque(maxlen=SUMMARY_PAIRS)
        self.timings: deque[dict[str, float]] = deque(maxlen=SUMMARY_PAIRS)
        self.hencky_sum = [0.0, 0]  # sum and count of hencky_areal over the whole run
        self.pub: zmq.Socket | None = None
        self.last_update: Update | None = None
        self.received: list[int] = []  # result seqs taken in, not yet confirmed to the source
        self.no_result = 0  # seqs >= 1 recorded without any worker's result (never 'completed')
        self.first_written: float | None = None  # unix time the first pair's metrics were written
        self.caught_up_at: float | None = None  # unix time the aggregator first had nothing waiting, after that
        self.record_s: dict[int, float] = {}  # seconds each frame took to record, until its pair is analysed
        # a frame's image-only analysis, started in a thread as it arrives (`FramePrep`)
        self.prep = FramePrep()
        # ... and its chunk of run.h5's /frames/image, deflated in another thread (`Hdf5Sink.frame_chunk`)
        self.chunks = FramePrep()
        # the PIV grid (x, y) of the first field: the frames' truth is compacted to it on intake (`compact_truth`)
        self.piv_grid: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def online(self) -> OnlineAnalysis | None:
        """The run's online analysis (the `AnalysisCore`'s)."""
        return self.core.online if self.core is not None else None

    @online.setter
    def online(self, online: OnlineAnalysis) -> None:  # a resume gives the rebuilt state
        self._core().online = online

    @property
    def clock(self) -> UncagingClock | None:
        """The run's uncaging clock (the `AnalysisCore`'s): t = 0, the scene's or found from the data."""
        return self.core.clock if self.core is not None else None

    @clock.setter
    def clock(self, clock: UncagingClock) -> None:
        self._core().clock = clock

    def _core(self) -> AnalysisCore:
        if self.core is None:
            self.core = AnalysisCore.__new__(AnalysisCore)  # its parts are set one by one (resume)
        return self.core

    @property
    def next_seq(self) -> int:
        """The next seq to analyse (a resume sets it: every earlier one is recorded)."""
        return self.buffer.next_pair

    @next_seq.setter
    def next_seq(self, seq: int) -> None:
        self.buffer.start_at(seq)

    @property
    def seen(self) -> set[int]:
        """Seqs whose frame is recorded."""
        return self.buffer.seen

    @seen.setter
    def seen(self, seqs: set[int]) -> None:
        self.buffer.seen = set(seqs)

    @property
    def stream(self) -> StreamConfig:
        """The run's stream settings (defaults before the run starts)."""
        return self.scene.stream if self.scene is not None else StreamConfig()

    # --- intake -------------------------------------------------------------------------------------
    def accept(self, msg: Message) -> None:
        """Take one decoded message (any order)."""
        h = msg.header
        if isinstance(h, RunStart):
            self._run_start(h)
            return
        if isinstance(h, Heartbeat) and (self.start is None or h.run_id == self.start.run_id):
            return
        if self.start is None:
            if len(self.early) < MAX_PENDING:
                self.early.append(msg)  # a worker's result may overtake the source's run_start
            else:
                self._bad("bad_before_run_start", f"{h.kind} before any run_start dropped")
            return
        if h.run_id != self.start.run_id:
            self._bad("bad_run_id", f"{h.kind} of run_id={h.run_id!r} in run {self.start.run_id} dropped")
        elif isinstance(h, RunStop):
            if self.stop_doc is None:
                self.stop_doc = h
                self.buffer.mark_alone([s for a, b in h.unanalysed for s in range(a, b + 1)])
        elif isinstance(h, FrameHeader):
            self._frame(msg)
        elif isinstance(h, ResultHeader):
            self._result(msg)
        elif not isinstance(h, Descriptor):
            self._bad("bad_unexpected_kind", f"{h.kind} message on the collect socket dropped")

    def _run_start(self, h: RunStart) -> None:
        if self.start is not None:
            self._bad("bad_duplicate_run_start", f"second run_start (run_id={h.run_id}) dropped")
        elif self.expected_run_id and h.run_id != self.expected_run_id:
            self._bad("bad_run_id", f"run_start for run_id={h.run_id}, expected {self.expected_run_id}")
        else:
            self._open(h)
            self.buffer.gap_wait_s = self.stream.gap_wait()
            for m in self.early:
                self.accept(m)
            self.early.clear()

    def _frame(self, msg: Message) -> None:
        h: FrameHeader = msg.header
        img = msg.arrays.get("image")
        shape, dtype = tuple(self.start.shape), np.dtype(self.start.dtype)
        if img is None or img.shape != shape or img.dtype != dtype:
            got = "none" if img is None else f"{img.dtype}{img.shape}"
            self._bad("bad_frame_shape", f"frame seq={h.seq} frame {h.index}: image {got}, expected {dtype}{shape}")
            return
        seq, frame = frame_from(msg)
        if self.piv_grid is not None and frame.truth:  # held until its field comes: keep truth on the grid only
            from .sinks.truth_grid import compact_truth

            frame = dataclasses.replace(frame, truth=compact_truth(frame.truth, *self.piv_grid))
        self.buffer.add_frame(seq, (h, frame), alone=h.reason not in ("", "first"))
        for sink in self.sinks:
            if hasattr(sink, "frame_chunk"):
                self.chunks.submit(seq, functools.partial(sink.frame_chunk, frame.image))
        if self.online is not None:
            self.prep.submit(seq, self.online.frame_job(frame.image))

    def _result(self, msg: Message) -> None:
        try:
            result = field_from(msg)
        except ProtocolError as err:
            count_bad(err, self.counts, log, where="collect")
            return
        self.received.append(result.seq)
        if self.piv_grid is None and result.field is not None:
            self.piv_grid = (np.array(result.field.x, np.float64), np.array(result.field.y, np.float64))
        self.counts["wire_bytes_results"] += sum(a.nbytes for a in msg.arrays.values())
        self.buffer.add_result(result.seq, result)

    def _bad(self, key: str, text: str) -> None:
        self.counts[key] += 1
        self.counts["bad_messages"] += 1
        log.warning("%s (%s)", text, key)

    def _open(self, start: RunStart) -> None:
        from gelstream.stream.sinks import BLOCK_ROWS, open_sinks

        if self.resume:
            from .resume import resume_aggregator

            resume_aggregator(self, start)
            return
        self.start = start
        self.scene = scene_from_dict(start.scene, origin=f"run_start {start.run_id}")
        self.sinks = open_sinks(self.out_dir, self.scene, run_id=start.run_id, versions=start.versions,
                                overwrite=self.overwrite, has_truth=start.has_truth,
                                frame_shape=tuple(start.shape), frame_dtype=start.dtype,
                                block_rows=BLOCK_ROWS)  # run.h5's pair rows in blocks (h5py costs per call)
        self._opening = [s.opened for s in self.sinks if getattr(s, "opened", None) is not None]
        if any(not e.is_set() for e in self._opening):
            self._hold_rows(True)
        self.core = AnalysisCore(self.scene, interval_s=start.interval_s)
        log.info("run %s: %s %s frames of %s %s -> %s", start.run_id, start.n_frames, self.scene.source.kind,
                 start.dtype, tuple(start.shape), self.out_dir)

    # --- release in order ---------------------------------------------------------------------------
    def release(self, *, force: bool = False) -> int:
        """Record the frames that are in order, then analyse the pairs that are; returns how many seqs."""
        if self.start is None:
            return 0
        for _seq, (h, frame) in self.buffer.frames_out(time.monotonic(), force=force):
            t = time.perf_counter()
            self._record(h, frame)
            self.record_s[h.seq] = time.perf_counter() - t
        if len(self.record_s) > 4 * MAX_PENDING:  # frames never analysed (gaps): keep it bounded
            self.record_s.clear()
        done: list[Any] = []
        t0 = time.monotonic()
        while force or time.monotonic() - t0 < RELEASE_TURN_S:  # the loop confirms and heartbeats in between
            if not force and self._hold_rows_until is not None and self.counts["results"] >= HOLD_LEAD_PAIRS:
                break  # the rerun recording is still opening: the analysis gets no further ahead of it
            item = self.buffer.pairs_out(force=force, limit=1)
            if not item:
                break
            done += item
            self._analyse(item[0].frame[0], item[0].frame[1], item[0].result)
        if self._hold_rows_until is not None and (all(e.is_set() for e in self._opening)
                                                  or time.monotonic() > self._hold_rows_until):
            self._hold_rows(False)
        for sink in self.sinks:  # run.h5: frames recorded without a pair analysed after them are flushed now
            if hasattr(sink, "flush_later"):
                sink.flush()
        return len(done)

    def _hold_rows(self, hold: bool) -> None:
        """run.h5 keeps its pair rows back while the rerun recording opens in its thread (at most `HOLD_ROWS_S`,
        `HOLD_LEAD_PAIRS` analysed): whoever sees pairs in run.h5 finds run.rrd there too (a resume keeps it)."""
        self._hold_rows_until = time.monotonic() + HOLD_ROWS_S if hold else None
        for sink in self.sinks:
            if hasattr(sink, "hold_rows"):
                sink.hold_rows = hold

    def _record(self, h: FrameHeader, frame: Frame) -> None:
        """A frame, in seq order, to every sink (its time since t = 0 as known now; a later t = 0 shifts it)."""
        rec = Frame(index=h.index, time_s=self.clock.time_s(h.time_s), image=np.asarray(frame.image),
                    wall_time=h.wall_time, truth=frame.truth, uncaging_signal=h.uncaging_signal)
        chunk = self.chunks.prepared(h.seq)
        for sink in self.sinks:
            if hasattr(sink, "flush_later"):  # run.h5: flushed with the pair's result (or at the end of the turn)
                sink.write_frame(rec, flush=False, **({"chunk": chunk} if hasattr(sink, "frame_chunk") else {}))
            else:
                sink.write_frame(rec)
        self.counts["frames_recorded"] += 1

    def _analyse(self, h: FrameHeader, frame: Frame, result: FieldResult | None) -> None:
        """A seq, in order, through the `AnalysisCore` (t = 0, then its pair's metrics or the frame's own checks)."""
        image = np.asarray(frame.image)
        record_s = self.record_s.pop(h.seq, None)
        fld = result.field if result is not None else None
        if fld is None and h.seq != 0:
            self.counts["frames_alone"] += 1  # recorded, not analysed
            self.no_result += result is None
        if result is not None:
            self._diagnostics(h, result)
        t1 = time.perf_counter()
        step = self.core.step(index=h.index, source_time_s=h.time_s, uncaging_signal=h.uncaging_signal, image=image,
                              field=fld, prepared=self.prep.prepared(h.seq))
        if step.uncaging is not None:
            self._uncaging(step.uncaging)
        if step.error is not None:
            self.counts["analysis_errors"] += 1
            tail = ": frame recorded, pair skipped" if fld is not None else ""
            log.error("frame %d: %s%s", h.index, step.error, tail)
        if step.update is None:
            return
        upd, t2 = step.update, time.perf_counter()
        timings = {**result.timings_s, "analysis_s": t2 - t1}
        if record_s is not None:
            timings["record_s"] = record_s
        pair = PairResult(index=h.index, time_s=step.time_s, field=fld, metrics=dict(upd.metrics),
                          maps=dict(upd.maps), timings_s=timings, truth=frame.truth)
        for sink in self.sinks:
            sink.write_result(pair)
        for ev in upd.events:
            self._event(ev)
        timings["sinks_s"] = time.perf_counter() - t2
        now = time.time()
        timings["latency_s"] = now - h.wall_time
        if self.first_written is None:
            self.first_written = now
        if self.caught_up_at is not None and h.wall_time >= self.caught_up_at:  # no start-up backlog ahead of it
            timings["latency_steady_s"] = timings["latency_s"]
        self.timings.append(timings)
        self.counts["results"] += 1
        metrics = _finite_or_none(upd.metrics)
        self.metrics_log.append(metrics)
        if metrics.get("hencky_areal") is not None:
            self.hencky_sum[0] += metrics["hencky_areal"]
            self.hencky_sum[1] += 1
        self.last_update = Update(run_id=self.start.run_id, seq=h.seq, index=h.index, time_s=step.time_s,
                                  metrics=metrics, events=[e.kind for e in upd.events], n_frames=self.start.n_frames)
        self._publish(self.last_update)

    def _diagnostics(self, h: FrameHeader, result: FieldResult) -> None:
        if result.nonfinite_px:
            self.counts["nonfinite_pairs"] += 1
            log.warning("frame %d: %d non-finite pixel(s) in the pair (zeroed for PIV)", h.index, result.nonfinite_px)
        if result.blank:
            self.counts["blank_pairs"] += 1
            log.warning("frame %d: a frame of the pair is blank (no texture): field invalid", h.index)
        if result.error:
            self.counts["pairs_failed"] += 1

    def _uncaging(self, event: Event) -> None:
        """The uncaging frame is found: times become times since it, earlier records are shifted to match."""
        offset = self.clock.offset_s
        for sink in self.sinks:
            shift = getattr(sink, "set_time_origin", None)
            if shift is not None:
                shift(offset)
        for doc in self.events:
            doc["time_s"] -= offset
        self._event(event)

    def _event(self, ev: Any) -> None:
        for sink in self.sinks:
            sink.write_event(ev)
        doc = event_doc(self.start.run_id if self.start is not None else "", ev)
        self.events.append({"kind": doc.event, "frame": doc.frame, "emitted_frame": doc.emitted_frame,
                            "time_s": doc.time_s, "confidence": float(ev.confidence), "detail": doc.detail})
        log.info("event %s at frame %d, emitted at frame %d (t=%.1f s, confidence %.2f)", ev.kind, ev.frame,
                 doc.emitted_frame, ev.time_s, ev.confidence)
        if self.start is not None:
            self._publish(doc)

    def welcome(self) -> None:
        """Send a new subscriber the run_start and the latest update (a late viewer starts with the state)."""
        if self.start is not None:
            self._publish(self.start)
        if self.last_update is not None:
            self._publish(self.last_update)

    def _publish(self, doc: Any) -> None:
        if self.pub is not None:
            try:
                self.pub.send_multipart(encode(doc), flags=zmq.NOBLOCK)
            except zmq.Again:
                pass

    # --- end ----------------------------------------------------------------------------------------
    def finish(self, reason: str) -> dict[str, Any]:
        """Run the end-of-run analysis, close every sink with the run-stop document, return it.

        The counts are the source's, then the aggregator's; an aggregator counter whose
        name the source already uses is stored as ``aggregator_<name>``.
        """
        self.release(force=True)
        self.prep.close()
        self.chunks.close()
        if self.online is not None:
            for ev in self.online.finish():
                self._event(ev)
        for sink in self.sinks:  # a sink behind a queue (rerun) reports the images it dropped
            self.counts.update(getattr(sink, "run_stop_counts", dict)())
        src = self.stop_doc
        if src is not None and self.buffer.forced:  # pairs the source gave up too: its `unanalysed` has them
            explained = sum(1 for seq in self.buffer.forced if any(a <= seq <= b for a, b in src.unanalysed))
            self.buffer.counts["fields_missing"] -= explained
        self.buffer.forced.clear()
        for k, v in self.buffer.counts.items():
            self.counts[k] = max(self.counts[k], v) if k == "pending_peak" else self.counts[k] + v
        self.buffer.counts.clear()
        final = src.reason if src is not None and reason == "completed" else reason
        if final == "completed" and self.no_result:
            final = "worker_lost"  # a pair was not analysed (its frame is recorded): the run did not complete
            log.warning("%d frame(s) recorded without analysis: the run ends worker_lost", self.no_result)
        counts = Counter(src.counts if src is not None else {})
        for k, v in self.counts.items():
            counts[k if k not in counts else f"aggregator_{k}"] += v
        expected = src.expected_seqs if src is not None and src.expected_seqs is not None else None
        stop = RunStop(
            run_id=self.start.run_id if self.start else "", wall_time=time.time(),
            reason=final,
            counts={k: int(v) for k, v in counts.items()}, gaps=gaps(self.buffer.seen, expected),
            expected_seqs=expected, truth_meta=dict(src.truth_meta) if src is not None else {},
            unanalysed=list(src.unanalysed) if src is not None else [],
            stage_counts={"source": dict(src.counts) if src is not None else {},
                          "aggregator": {k: int(v) for k, v in self.counts.items()}},
            analysis_summary=self._analysis_summary(),
            uncaging=self.clock.summary() if self.clock is not None else {},
            timings=self.timing_stats(),
        )
        self._write_offline()
        if self.start is not None:  # live consumers learn that the run is over (lossy, like every PUB message)
            self._publish(stop)
        doc = stop.model_dump(mode="json")
        for sink in self.sinks:
            try:
                sink.close(doc)
            except Exception as err:  # one failing sink must not keep the others open
                log.error("closing %s failed: %s", getattr(sink, "path", sink), err)
        return doc

    def _write_offline(self) -> None:
        """Whole-run arrays (the offline correlation matrix and its kurtosis) to sinks that keep them."""
        if self.online is None:
            return
        try:
            arrays = self.online.offline_arrays()
        except Exception as err:  # the files must close whatever the offline analysis does
            log.error("end-of-run offline arrays failed: %s", err)
            self.counts["analysis_summary_errors"] += 1
            return
        for sink in self.sinks:
            if arrays and hasattr(sink, "write_offline"):
                sink.write_offline(arrays)

    def _analysis_summary(self) -> dict[str, float | None]:
        """Whole-run numbers of the analysis (offline stall and rise times, activity decay rates, t_relax)."""
        if self.online is None:
            return {}
        try:
            return _finite_or_none(self.online.summary())
        except Exception as err:  # the files must close whatever the summary does
            log.error("end-of-run analysis summary failed: %s", err)
            self.counts["analysis_summary_errors"] += 1
            return {}

    def timing_stats(self) -> dict[str, dict[str, float]]:
        """p50, p95, mean, max and n of every per-pair time of the last `SUMMARY_PAIRS` pairs, by key."""
        keys = sorted({k for t in self.timings for k in t})
        out: dict[str, dict[str, float]] = {}
        for key in keys:
            vals = np.array([t[key] for t in self.timings if key in t], np.float64)
            vals = vals[np.isfinite(vals)]
            if vals.size:
                p50, p95 = np.percentile(vals, [50.0, 95.0])
                out[key] = {"p50": float(p50), "p95": float(p95), "mean": float(vals.mean()),
                            "max": float(vals.max()), "n": float(vals.size)}
        return out

    def summary(self, doc: dict[str, Any]) -> dict[str, Any]:
        """A short summary of the run (printed by ``gelstream demo``)."""
        tim: dict[str, float] = {}
        stats = self.timing_stats()
        for which in ("median", "p95"):
            for key in ("piv_s", "analysis_s", "sinks_s", "latency_s"):
                if key in stats:
                    tim[f"{key[:-2]}_{which}_s"] = stats[key]["p50" if which == "median" else "p95"]
        return {
            "run_stop": doc, "frames": self.counts["frames_recorded"], "results": self.counts["results"],
            "mean_hencky_areal": self.hencky_sum[0] / self.hencky_sum[1] if self.hencky_sum[1] else None,
            "final_metrics": self.metrics_log[-1] if self.metrics_log else {},
            "events": self.events, "timings": tim,
            "files": [str(getattr(s, "path", "")) for s in self.sinks],
        }


def _confirm(sock: zmq.Socket, agg: Aggregator, heartbeat: Ticker) -> None:
    """Tell the source which seqs arrived (so it re-sends only what a dead worker really lost)."""
    run_id = agg.start.run_id if agg.start is not None else ""
    try:
        if agg.received and agg.start is not None:
            sock.send_multipart(encode(Received(run_id=run_id, seqs=agg.received)), flags=zmq.NOBLOCK)
            agg.received = []
        if heartbeat.due() and agg.start is not None:  # the source checks the run_id of every message
            sock.send_multipart(encode(Heartbeat(run_id=run_id, sender="aggregator", wall_time=time.time())),
                                flags=zmq.NOBLOCK)
    except zmq.Again:  # the source is gone or slow: confirmations wait for the next turn
        pass


SUBSCRIPTIONS_PER_TURN = 64
"""Most subscription messages taken from the viewers' socket per loop turn: a flood cannot stall the lossless path."""


def _take_subscriptions(pub: zmq.Socket, agg: Aggregator) -> None:
    """Read at most `SUBSCRIPTIONS_PER_TURN` (un)subscriptions; welcome new viewers once per turn, however many."""
    subscribed = False
    for _ in range(SUBSCRIPTIONS_PER_TURN):
        if not pub.poll(0):
            break
        subscribed |= pub.recv()[:1] == b"\x01"
    if subscribed:  # a viewer subscribed: welcome it with the current state
        agg.welcome()


def _count_handshakes(monitor: HandshakeMonitor, agg: Aggregator) -> None:
    for line in monitor.poll():
        agg.counts["bad_handshakes"] += 1
        agg.counts["bad_messages"] += 1
        log.warning("%s: connection dropped (bad_handshakes)", line)


def run_aggregator(
    endpoints: Endpoints,
    *,
    out_dir: Path,
    overwrite: bool = False,
    stop: StopFlag | None = None,
    peer_timeout_s: float | None = None,
    first_contact_s: float | None = None,
    summary_path: Path | None = None,
    run_id: str | None = None,
    keys: CurveKeys | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Run the aggregator until the run ends; returns the summary (and writes it to ``summary_path``).

    Parameters
    ----------
    endpoints : Endpoints
        ``collect`` and ``events`` are bound here.
    out_dir : Path
        Folder of ``run.h5`` and ``run.rrd``.
    overwrite : bool
        Replace existing outputs.
    peer_timeout_s : float, optional
        Silence of the source after which the run is closed (default: the run's ``stream.peer_timeout_s``).
    first_contact_s : float, optional
        How long to wait for a run_start, s (default: ``StreamConfig().start_up_s`` + 2 peer timeouts).
    run_id : str, optional
        Accept only this run.
    resume : bool
        Continue the run whose run.h5 is in ``out_dir`` (`gelstream.stream.resume`).
    """
    stage = _AggregatorStage(endpoints, out_dir=out_dir, overwrite=overwrite, stop=stop, run_id=run_id, keys=keys,
                             peer_timeout_s=peer_timeout_s, first_contact_s=first_contact_s)
    stage.agg.resume = resume
    try:
        with profiled("aggregator"):
            reason = stage.loop()
        time.sleep(0.05)
        _count_handshakes(stage.monitor, stage.agg)
        doc = stage.agg.finish(reason)
    except BaseException as err:  # a failing sink or metric: close what was written, then report
        log.error("aggregator failed: %s: %s: closing the outputs", type(err).__name__, err)
        try:
            stage.agg.finish(f"aggregator_error: {type(err).__name__}: {err}")
        except Exception as err2:
            log.error("closing after the failure failed too: %s", err2)
        raise
    finally:
        stage.close()
    summary = stage.agg.summary(doc)
    if summary_path is not None:
        Path(summary_path).write_text(json.dumps(summary, indent=1))
    log.info("run %s closed: %s; %d frames, %d results; counts %s", doc["run_id"], doc["reason"],
             summary["frames"], summary["results"], doc["counts"])
    return summary


class _AggregatorStage:
    """The sockets and the receive loop of the aggregator."""

    def __init__(self, endpoints: Endpoints, *, out_dir: Path, overwrite: bool, stop: StopFlag | None,
                 run_id: str | None, keys: CurveKeys | None, peer_timeout_s: float | None,
                 first_contact_s: float | None) -> None:
        self.stop = stop if stop is not None else StopFlag()
        defaults = StreamConfig()
        self.ctx = zmq.Context()
        self.auth = start_authenticator(self.ctx, keys)  # with keys: only the run's peers get through the handshake
        self.pull = make_socket(self.ctx, zmq.PULL, hwm=8, bind=endpoints.collect, keys=keys)
        self.pub = make_socket(self.ctx, zmq.XPUB, hwm=64, bind=endpoints.events, keys=keys)
        endpoints = endpoints.bound("collect", self.pull).bound("events", self.pub)  # port 0: report the ports got
        # the source's port is known once it has bound it: connected at the first confirmation
        self.confirm = LazySocket(self.ctx, zmq.DEALER, hwm=64, endpoints=endpoints, name="work",
                                  identity=b"aggregator", keys=keys)
        self.pub.setsockopt(zmq.XPUB_VERBOSE, 1)
        self.monitor = HandshakeMonitor(self.pull)
        log.info("listening: collect=%s events=%s -> %s", endpoints.collect, endpoints.events, out_dir)
        self.agg = Aggregator(out_dir=out_dir, overwrite=overwrite, expected_run_id=run_id)
        self.agg.pub = self.pub
        self.peer_timeout_s = peer_timeout_s  # None: the run's
        self.liveness = Liveness(peer_timeout_s or defaults.peer_timeout_s)
        self.heartbeat = Ticker(defaults.heartbeat_s)
        self.heap_trim = HeapTrim()
        self.first_contact_s = first_contact_s if first_contact_s is not None else (
            defaults.start_up_s + 2 * defaults.peer_timeout_s)

    def loop(self) -> str:
        """Take messages, confirm them, release in order, until the run ends; returns the reason."""
        started = time.monotonic()
        stop_seen_at: float | None = None
        stopped_at: float | None = None
        agg = self.agg
        while True:
            if self.stop and stopped_at is None:
                stopped_at = time.monotonic()  # keep taking what is in flight, briefly
            if stopped_at is not None and (time.monotonic() - stopped_at > INTERRUPT_DRAIN_S or self._all_in()):
                return self.stop.reason or "interrupted"
            _take_subscriptions(self.pub, agg)
            _count_handshakes(self.monitor, agg)
            self._intake()
            _confirm(self.confirm, agg, self.heartbeat)
            agg.release()
            self.heap_trim.tick()  # the held frames' pages go back once they are freed (`HeapTrim`)
            now = time.monotonic()
            backlog = bool(self.pull.poll(0))  # not silent: we are behind
            if agg.caught_up_at is None and agg.first_written is not None and not backlog and not agg.buffer.held():
                agg.caught_up_at = time.time()  # the start-up backlog is worked off
            if agg.stop_doc is not None:
                stop_seen_at = stop_seen_at if stop_seen_at is not None else now
                if self._all_in() and stopped_at is None:
                    return "completed"
                if now - stop_seen_at > self.liveness.timeout_s and not backlog:
                    log.warning("run_stop seen but seq %d.. missing after %.1f s: closing", agg.buffer.next_pair,
                                self.liveness.timeout_s)
                    return "completed"
            elif agg.start is not None and self.liveness.dead(now) and not backlog:
                log.warning("source silent for %.1f s: closing the run", self.liveness.timeout_s)
                return "source_lost"
            elif agg.start is None and now - started > self.first_contact_s:
                return "no_source"

    def _all_in(self) -> bool:
        """Every seq the source announced is recorded and analysed."""
        agg = self.agg
        return agg.stop_doc is not None and agg.buffer.next_pair >= (agg.stop_doc.expected_seqs or 0) and \
            not agg.buffer.held()

    def _intake(self) -> None:
        """Read at most 32 messages; none while more than MAX_PENDING seqs are held.

        Bounded intake: the PULL is left to fill, so its high-water mark pushes back on the workers and the
        source (and a slow aggregator's memory stays flat); one more than MAX_PENDING still lets the
        buffer give up a missing seq.
        """
        agg = self.agg
        n = 0
        while n < 32 and agg.buffer.held() <= MAX_PENDING and self.pull.poll(0 if n else 100):
            m = decode_counted(self.pull.recv_multipart(copy=False), agg.counts, log, where="collect")
            n += 1
            if m is None:
                continue
            had_start = agg.start is not None
            agg.accept(m)
            if m.kind in ("run_start", "heartbeat", "run_stop", "frame", "descriptor") and agg.start is not None \
                    and m.header.run_id == agg.start.run_id:  # another run's messages keep no source alive
                self.liveness.saw("source")
            if agg.start is not None and not had_start:  # the run's own stream settings from now on
                if self.peer_timeout_s is None:
                    self.liveness.timeout_s = agg.stream.peer_timeout_s
                self.heartbeat = Ticker(agg.stream.heartbeat_s)

    def close(self) -> None:
        """Close the sockets (the run_stop just published reaches the viewers)."""
        self.monitor.close()
        self.pull.close(0)
        self.pub.close(linger=200)
        self.confirm.close(0)
        if self.auth is not None:
            self.auth.stop()
        self.ctx.term()
