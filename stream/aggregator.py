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

import json
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from gelstream.acquisition.checks import robust_mean
from gelstream.analysis.events import Event
from gelstream.analysis.online import OnlineAnalysis
from gelstream.analysis.uncaging import UncagingClock, UncagingResult
from gelstream.analysis.vectorfield import VectorField

from .curve import CurveKeys, start_authenticator
from .frame import Frame
from .messages import (
    Descriptor,
    EventDoc,
    FrameHeader,
    Heartbeat,
    Message,
    Received,
    ResultHeader,
    RunStart,
    RunStop,
    Update,
    encode,
    truth_from,
)
from .results import PairResult
from .scene import Scene, scene_from_dict
from .sockets import Endpoints, HandshakeMonitor, LazySocket, Liveness, Ticker, gaps, make_socket
from .stage import MAX_PENDING, StopFlag, decode_counted, stage_logger

log = stage_logger("aggregator")

SUMMARY_PAIRS = 1000
"""The summary's timing medians are over the last this many pairs (per-pair lists would grow with the run)."""
INTERRUPT_DRAIN_S = 1.5
"""After SIGINT/SIGTERM, how long the aggregator still takes messages in flight before closing, s."""


def online_from_scene(scene: Scene, *, interval_s: float) -> OnlineAnalysis:
    """The `OnlineAnalysis` a scene asks for, every option passed by keyword."""
    m, b = scene.metrics, scene.boundary
    walls = (b.left_wall_px, b.right_wall_px) if b.kind == "pinned" else None
    return OnlineAnalysis(
        interval_s=interval_s, boundary=b.kind, walls_px=walls, events=scene.enabled_events(),
        strain_fit_k=m.strain_fit_k, j_min=m.j_min, anisotropy_floor=m.anisotropy_floor, order=m.order,
        intermittency=m.intermittency, history_frames=m.intermittency_history_frames,
        boundary_strain=m.boundary_strain, G=m.stress_model.G, eta=m.stress_model.eta, zeta=m.stress_model.zeta,
        beta_per_s=m.stress_model.beta_per_s, stall_k_sd=m.stall_k_sd, stall_m_frames=m.stall_m_frames,
        baseline_frames=m.baseline_frames, pixel_size_um=scene.pixel_size_um,
        uncaging_time_s=scene.uncaging_offset_s, segmentation_smooth_px=m.segmentation_smooth_px,
        segmentation_min_contrast=m.segmentation_min_contrast,
        anisotropy_floor_noise_sd=m.anisotropy_floor_noise_sd, intermittency_field=m.intermittency_field,
        intermittency_snr_min=m.intermittency_snr_min, stress_tensor=m.stress_model.tensor,
    )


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
    """State of one run at the aggregator (sinks, reorder buffer, counters)."""

    def __init__(self, *, out_dir: Path, overwrite: bool, expected_run_id: str | None = None,
                 resume: bool = False) -> None:
        self.out_dir = Path(out_dir)
        self.overwrite = overwrite
        self.resume = resume  # continue the run.h5 in out_dir (gelstream.stream.resume)
        self.expected_run_id = expected_run_id
        self.start: RunStart | None = None
        self.scene: Scene | None = None
        self.sinks: list[Any] = []
        self.online: OnlineAnalysis | None = None
        self.clock: UncagingClock | None = None  # t = 0: the scene's, or found from the uncaging signal
        self.pending: dict[int, Message] = {}
        self.early: list[Message] = []
        self.next_seq = 0
        self.seen: set[int] = set()
        self.counts: Counter = Counter()
        self.stop_doc: RunStop | None = None
        self.events: list[dict[str, Any]] = []
        # the last pairs only (the summary's medians and final metrics): memory stays flat over a long run
        self.metrics_log: deque[dict[str, float | None]] = deque(maxlen=SUMMARY_PAIRS)
        self.timings: deque[dict[str, float]] = deque(maxlen=SUMMARY_PAIRS)
        self.hencky_sum = [0.0, 0]  # sum and count of hencky_areal over the whole run
        self.pub: zmq.Socket | None = None
        self.last_update: Update | None = None
        self.received: list[int] = []  # seqs taken in, not yet confirmed to the source
        self.stalled_since: float | None = None  # when the next seq was first found missing
        self.skip_after_s = 21.0  # a missing seq is given up after this (re-sends take a peer timeout)

    # --- intake -------------------------------------------------------------------------------------
    def accept(self, msg: Message) -> None:
        """Take one decoded message (any order)."""
        h = msg.header
        if isinstance(h, Heartbeat):
            return
        if isinstance(h, RunStart):
            if self.start is not None:
                self._bad("bad_duplicate_run_start", f"second run_start (run_id={h.run_id}) dropped")
                return
            if self.expected_run_id and h.run_id != self.expected_run_id:
                self._bad("bad_run_id", f"run_start for run_id={h.run_id}, expected {self.expected_run_id}")
                return
            self._open(h)
            for m in self.early:
                self.accept(m)
            self.early.clear()
            return
        if self.start is None:
            if len(self.early) < MAX_PENDING:
                self.early.append(msg)  # a worker's result may overtake the source's run_start
            else:
                self._bad("bad_before_run_start", f"{h.kind} before any run_start dropped")
            return
        if h.run_id != self.start.run_id:
            self._bad("bad_run_id", f"{h.kind} of run_id={h.run_id!r} in run {self.start.run_id} dropped")
            return
        if isinstance(h, Descriptor):
            return
        if isinstance(h, RunStop):
            if self.stop_doc is None:
                self.stop_doc = h
            return
        if isinstance(h, (FrameHeader, ResultHeader)) and h.kind in ("frame", "result"):
            if not self._check_shapes(msg):
                return
            self.received.append(h.seq)
            if h.seq < self.next_seq or (h.seq in self.pending and not self._better(msg, self.pending[h.seq])):
                self.counts["duplicate_seq"] += 1
                return
            self.pending[h.seq] = msg
            self.counts["pending_peak"] = max(self.counts["pending_peak"], len(self.pending))
            return
        self._bad("bad_unexpected_kind", f"{h.kind} message on the collect socket dropped")

    @staticmethod
    def _better(new: Message, old: Message) -> bool:
        return new.kind == "result" and old.kind == "frame"

    def _check_shapes(self, msg: Message) -> bool:
        h = msg.header
        img = msg.arrays.get("image")
        shape, dtype = tuple(self.start.shape), np.dtype(self.start.dtype)
        if img is None or img.shape != shape or img.dtype != dtype:
            got = "none" if img is None else f"{img.dtype}{img.shape}"
            self._bad("bad_frame_shape", f"{h.kind} seq={h.seq} frame {h.index}: image {got}, expected {dtype}{shape}")
            return False
        if h.kind == "result":
            need = ("x", "y", "u", "v", "valid", "quality")
            if any(k not in msg.arrays for k in need):
                self._bad("bad_result_buffers", f"result seq={h.seq} lacks one of {need}")
                return False
            grid = (msg.arrays["y"].size, msg.arrays["x"].size)
            if any(msg.arrays[k].shape != grid for k in ("u", "v", "valid", "quality")):
                self._bad("bad_result_buffers", f"result seq={h.seq}: field arrays disagree with grid {grid}")
                return False
        return True

    def _bad(self, key: str, text: str) -> None:
        self.counts[key] += 1
        self.counts["bad_messages"] += 1
        log.warning("%s (%s)", text, key)

    def _open(self, start: RunStart) -> None:
        from gelstream.stream.sinks import open_sinks

        if self.resume:
            from .resume import resume_aggregator

            resume_aggregator(self, start)
            return
        self.start = start
        self.scene = scene_from_dict(start.scene, origin=f"run_start {start.run_id}")
        self.sinks = open_sinks(self.out_dir, self.scene, run_id=start.run_id, versions=start.versions,
                                overwrite=self.overwrite, has_truth=start.has_truth,
                                frame_shape=tuple(start.shape), frame_dtype=start.dtype)
        self.online = online_from_scene(self.scene, interval_s=start.interval_s)
        self.clock = UncagingClock(self.scene.uncaging_method())
        log.info("run %s: %s %s frames of %s %s -> %s", start.run_id, start.n_frames, self.scene.source.kind,
                 start.dtype, tuple(start.shape), self.out_dir)

    # --- release in order ---------------------------------------------------------------------------
    def release(self, *, force: bool = False, budget_s: float | None = None) -> int:
        """Process pending messages in seq order; returns how many.

        ``force`` skips over missing seqs; ``budget_s`` stops after that much time, so the
        receive loop turns often (heartbeats, confirmations) even with a backlog.
        """
        n = 0
        t_end = None if budget_s is None else time.monotonic() + budget_s
        while self.pending and (t_end is None or time.monotonic() < t_end):
            if self.next_seq not in self.pending:
                now = time.monotonic()
                self.stalled_since = self.stalled_since or now
                if not (force or len(self.pending) > MAX_PENDING or now - self.stalled_since > self.skip_after_s):
                    break
                log.warning("seq %d..%d missing: skipped (reported as a gap)", self.next_seq, min(self.pending) - 1)
                self.next_seq = min(self.pending)
            self.stalled_since = None
            msg = self.pending.pop(self.next_seq)
            self.next_seq += 1
            self._process(msg)
            n += 1
        return n

    def _process(self, msg: Message) -> None:
        h = msg.header
        t0 = time.perf_counter()
        image = np.asarray(msg.arrays["image"])
        truth = truth_from(msg)
        # a flash is seen in the analysed channel; a step in the uncaging channel (the source's signal)
        signal = robust_mean(image) if self.clock.method == "flash" and self.clock.searching else h.uncaging_signal
        found = self.clock.update(h.index, signal, h.time_s)
        if found is not None:
            self._uncaging(found)
        time_s = self.clock.time_s(h.time_s)
        frame = Frame(index=h.index, time_s=time_s, image=image, wall_time=h.wall_time, truth=truth,
                      uncaging_signal=h.uncaging_signal)
        self.seen.add(h.seq)
        for sink in self.sinks:
            sink.write_frame(frame)
        self.counts["frames_recorded"] += 1
        if h.kind == "frame":
            if h.reason not in ("", "first"):
                self.counts["frames_alone"] += 1  # recorded without analysis
            try:  # its quality (a flash at the first frame) and its mask, for the next pair
                self.online.observe_frame(image, index=h.index)
            except Exception as err:
                self.counts["analysis_errors"] += 1
                log.error("frame %d: frame checks failed (%s: %s)", h.index, type(err).__name__, err)
            return
        if h.nonfinite_px:
            self.counts["nonfinite_pairs"] += 1
            log.warning("frame %d: %d non-finite pixel(s) in the pair (zeroed for PIV)", h.index, h.nonfinite_px)
        if h.blank:
            self.counts["blank_pairs"] += 1
            log.warning("frame %d: a frame of the pair is blank (no texture): field invalid", h.index)
        a = msg.arrays
        field = VectorField(x=np.array(a["x"]), y=np.array(a["y"]), u=np.array(a["u"]), v=np.array(a["v"]),
                            valid=np.array(a["valid"]), quality=np.array(a["quality"]), settings=dict(h.settings))
        t1 = time.perf_counter()
        try:
            upd = self.online.update(field, image, index=h.index, time_s=time_s)
        except Exception as err:  # one pair the metrics cannot digest must not end the run
            self.counts["analysis_errors"] += 1
            log.error("frame %d: metrics failed (%s: %s): frame recorded, pair skipped", h.index,
                      type(err).__name__, err)
            return
        t2 = time.perf_counter()
        timings = {**h.timings_s, "analysis_s": t2 - t1}
        result = PairResult(index=h.index, time_s=time_s, field=field, metrics=dict(upd.metrics),
                            maps=dict(upd.maps), timings_s=timings, truth=truth)
        for sink in self.sinks:
            sink.write_result(result)
        for ev in upd.events:
            self._event(ev)
        timings["sinks_s"] = time.perf_counter() - t2 - 0.0
        timings["aggregator_s"] = time.perf_counter() - t0
        timings["latency_s"] = time.time() - h.wall_time
        self.timings.append(timings)
        self.counts["results"] += 1
        metrics = _finite_or_none(upd.metrics)
        self.metrics_log.append(metrics)
        if metrics.get("hencky_areal") is not None:
            self.hencky_sum[0] += metrics["hencky_areal"]
            self.hencky_sum[1] += 1
        self.last_update = Update(run_id=self.start.run_id, seq=h.seq, index=h.index, time_s=time_s,
                                  metrics=metrics, events=[e.kind for e in upd.events], n_frames=self.start.n_frames)
        self._publish(self.last_update)

    def _uncaging(self, found: UncagingResult) -> None:
        """The uncaging frame is found: times become times since it, earlier records are shifted to match."""
        c = self.clock
        for sink in self.sinks:
            shift = getattr(sink, "set_time_origin", None)
            if shift is not None:
                shift(c.offset_s)
        for doc in self.events:
            doc["time_s"] -= c.offset_s
        set_uncaging = getattr(self.online, "set_uncaging", None)
        if set_uncaging is not None:
            set_uncaging(c.frame, c.offset_s)
        detail = (f"{found.method}: rise {found.excess:.4g} over threshold {found.threshold:.4g}, "
                  f"emitted at frame {c.emitted_frame}")
        self._event(Event("uncaging", c.frame, 0.0, found.confidence, detail, emitted_frame=c.emitted_frame))

    def _event(self, ev: Any) -> None:
        for sink in self.sinks:
            sink.write_event(ev)
        emitted = -1 if getattr(ev, "emitted_frame", None) is None else int(ev.emitted_frame)
        doc = {"kind": ev.kind, "frame": int(ev.frame), "emitted_frame": emitted, "time_s": float(ev.time_s),
               "confidence": float(ev.confidence), "detail": ev.detail}
        self.events.append(doc)
        log.info("event %s at frame %d, emitted at frame %d (t=%.1f s, confidence %.2f)", ev.kind, ev.frame,
                 emitted, ev.time_s, ev.confidence)
        if self.start is not None:
            self._publish(EventDoc(run_id=self.start.run_id, event=ev.kind, frame=int(ev.frame), emitted_frame=emitted,
                                   time_s=float(ev.time_s), confidence=float(np.clip(ev.confidence, 0.0, 1.0)),
                                   detail=ev.detail))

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
        if self.online is not None:
            for ev in self.online.finish():
                self._event(ev)
        for sink in self.sinks:  # a sink behind a queue (rerun) reports the images it dropped
            self.counts.update(getattr(sink, "run_stop_counts", dict)())
        src = self.stop_doc
        counts = Counter(src.counts if src is not None else {})
        for k, v in self.counts.items():
            counts[k if k not in counts else f"aggregator_{k}"] += v
        expected = src.expected_seqs if src is not None and src.expected_seqs is not None else None
        final_reason = src.reason if src is not None and reason == "completed" else reason
        doc = {
            "schema_version": 1, "run_id": self.start.run_id if self.start else "", "kind": "run_stop",
            "reason": final_reason, "wall_time": time.time(), "counts": dict(counts),
            "gaps": gaps(self.seen, expected), "expected_seqs": expected,
            "truth_meta": dict(src.truth_meta) if src is not None else {},
            "analysis_summary": self._analysis_summary(),
            "uncaging": self.clock.summary() if self.clock is not None else {},
        }
        self._write_offline()
        if self.start is not None:  # live consumers learn that the run is over (lossy, like every PUB message)
            self._publish(RunStop(run_id=self.start.run_id, reason=final_reason, wall_time=doc["wall_time"],
                                  counts={k: int(v) for k, v in counts.items()}, gaps=doc["gaps"],
                                  expected_seqs=expected))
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

    def summary(self, doc: dict[str, Any]) -> dict[str, Any]:
        """A short summary of the run (printed by ``gelstream demo``)."""
        tim: dict[str, float] = {}
        for key in ("piv_s", "analysis_s", "sinks_s", "latency_s"):
            vals = [t[key] for t in self.timings if key in t]
            if vals:
                tim[f"{key[:-2]}_median_s"] = float(np.median(vals))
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
        if heartbeat.due():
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
    first_contact_s: float = 120.0,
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
        Silence of the source after which the run is closed (default: the scene's).
    first_contact_s : float
        How long to wait for a run_start, s.
    run_id : str, optional
        Accept only this run.
    resume : bool
        Continue the run whose run.h5 is in ``out_dir`` (`gelstream.stream.resume`).
    """
    stop = stop if stop is not None else StopFlag()
    ctx = zmq.Context()
    auth = start_authenticator(ctx, keys)  # with keys: only the run's peers get through the handshake
    pull = make_socket(ctx, zmq.PULL, hwm=8, bind=endpoints.collect, keys=keys)
    pub = make_socket(ctx, zmq.XPUB, hwm=64, bind=endpoints.events, keys=keys)
    endpoints = endpoints.bound("collect", pull).bound("events", pub)  # port 0: report the ports got
    # the source's port is known once it has bound it: connected at the first confirmation
    confirm = LazySocket(ctx, zmq.DEALER, hwm=64, endpoints=endpoints, name="work", identity=b"aggregator", keys=keys)
    heartbeat = Ticker(1.0)
    pub.setsockopt(zmq.XPUB_VERBOSE, 1)
    monitor = HandshakeMonitor(pull)
    log.info("listening: collect=%s events=%s -> %s", endpoints.collect, endpoints.events, out_dir)
    agg = Aggregator(out_dir=out_dir, overwrite=overwrite, expected_run_id=run_id, resume=resume)
    agg.pub = pub
    liveness = Liveness(peer_timeout_s or 10.0)
    agg.skip_after_s = 2 * liveness.timeout_s + 1.0
    started = time.monotonic()
    reason = "completed"
    stop_seen_at: float | None = None
    stopped_at: float | None = None
    try:
        while True:
            if stop and stopped_at is None:
                stopped_at = time.monotonic()  # keep taking what is in flight, briefly
            if stopped_at is not None and (time.monotonic() - stopped_at > INTERRUPT_DRAIN_S or (
                    agg.stop_doc is not None and agg.next_seq >= (agg.stop_doc.expected_seqs or 0))):
                reason = stop.reason or "interrupted"
                break
            _take_subscriptions(pub, agg)
            _count_handshakes(monitor, agg)
            n = 0
            # bounded intake: past MAX_PENDING held messages the PULL is left to fill, so its high-water
            # mark pushes back on the workers and the source (and a slow aggregator's memory stays flat);
            # one more than MAX_PENDING still lets `release` give up a missing seq
            while n < 32 and len(agg.pending) <= MAX_PENDING and pull.poll(0 if n else 100):
                m = decode_counted(pull.recv_multipart(copy=False), agg.counts, log, where="collect")
                n += 1
                if m is None:
                    continue
                if m.kind in ("run_start", "heartbeat", "run_stop", "frame", "descriptor"):
                    liveness.saw("source")
                if m.kind == "run_start" and peer_timeout_s is None:
                    liveness.timeout_s = float(m.header.scene.get("stream", {}).get("peer_timeout_s", 10.0))
                    agg.skip_after_s = 2 * liveness.timeout_s + 1.0
                agg.accept(m)
            _confirm(confirm, agg, heartbeat)
            agg.release(budget_s=0.2)
            now = time.monotonic()
            backlog = agg.next_seq in agg.pending or bool(pull.poll(0))  # not silent: we are behind
            if agg.stop_doc is not None:
                if stop_seen_at is None:
                    stop_seen_at = now
                expected = agg.stop_doc.expected_seqs or 0
                if agg.next_seq >= expected and not agg.pending and stopped_at is None:
                    break
                if now - stop_seen_at > liveness.timeout_s and not backlog:
                    log.warning("run_stop seen but seq %d.. missing after %.1f s: closing", agg.next_seq,
                                liveness.timeout_s)
                    break
            elif agg.start is not None and liveness.dead(now) and not backlog:
                reason = "source_lost"
                log.warning("source silent for %.1f s: closing the run", liveness.timeout_s)
                break
            elif agg.start is None and now - started > first_contact_s:
                reason = "no_source"
                break
        time.sleep(0.05)
        _count_handshakes(monitor, agg)
        doc = agg.finish(reason)
    except BaseException as err:  # a failing sink or metric: close what was written, then report
        log.error("aggregator failed: %s: %s: closing the outputs", type(err).__name__, err)
        try:
            agg.finish(f"aggregator_error: {type(err).__name__}: {err}")
        except Exception as err2:
            log.error("closing after the failure failed too: %s", err2)
        raise
    finally:
        monitor.close()
        pull.close(0)
        pub.close(linger=200)  # the run_stop just published reaches the viewers
        confirm.close(0)
        if auth is not None:
            auth.stop()
        ctx.term()
    summary = agg.summary(doc)
    if summary_path is not None:
        Path(summary_path).write_text(json.dumps(summary, indent=1))
    log.info("run %s closed: %s; %d frames, %d results; counts %s", doc["run_id"], doc["reason"],
             summary["frames"], summary["results"], doc["counts"])
    return summary
