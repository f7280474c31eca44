"""The source stage: reads frames, sends each once to the aggregator, deals pairs to workers with credit.

Every frame goes once to the aggregator (``frame``), for recording and analysis, as soon as it is
read: recording never waits for analysis. Every frame after the first also makes the pair
(seq - 1, seq), dealt to one worker by the `Dispatcher` (stream/dispatch.py: credit, blocks of
consecutive pairs, outstanding until the aggregator confirms the result, re-sent when a worker dies or
stalls, flow control). A worker gets the run's ``run_start`` before its first pair (the PIV settings).

Workers gone: when no worker is left (dead, or stalled: heartbeats but no result for
``stream.result_timeout_s``), the source keeps reading: for ``peer_timeout_s`` frames past the flow
window go to the aggregator alone (recorded, not analysed), and a worker that (re)joins in that time
gets the pairs still pending. After ``peer_timeout_s`` the pending pairs are given up and every further
frame is read and sent alone, to the end of the source; a worker that joins later gets the pairs of the
frames read from then on. A run in which any pair went unanalysed ends ``worker_lost`` (never
``completed``; ``no_worker`` when no worker ever came within ``worker_wait_s``): every frame read is
recorded, the seqs never analysed are listed in the run-stop's ``unanalysed`` and counted
(``frames_unanalysed`` here, ``frames_alone`` at the aggregator).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import Counter, deque
from typing import Any

import numpy as np
import zmq

from gelstream.contract.frame import Frame
from gelstream.contract.scene import Scene, check_scene_fits_frame
from gelstream.errors import GelstreamError

from .codec import doc_parts, frame_parts, pair_parts, payload_nbytes
from .curve import CurveKeys, start_authenticator
from .dispatch import Dispatcher, Send, ranges
from .messages import (
    DataKey,
    Descriptor,
    Heartbeat,
    Ready,
    Received,
    RunStart,
    RunStop,
    json_scalars,
)
from .sockets import Endpoints, Liveness, Ticker, make_socket
from .stage import UNCONFIRMED_WINDOW, StopFlag, decode_counted, package_versions, send_or_stop, stage_logger

log = stage_logger("source")
_END = object()
CONTROL_MESSAGES_PER_TURN = 256
"""Most messages taken from the work socket per loop turn (credit, acks, heartbeats, or a flood of junk)."""


def _reader(source: Any, out: queue.Queue, stop: threading.Event, spill: list) -> None:
    """Iterate the frame source in a thread (it may block on pacing or a watched folder)."""
    try:
        for frame in source:
            while not stop.is_set():
                try:
                    out.put(frame, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if stop.is_set():
                spill.append(frame)  # read but not queued: still recorded
                return
        out.put(_END)
    except Exception as err:  # reported as the run's stop reason, never lost
        out.put(err)


def _signal(frame: Frame) -> float | None:
    """The frame's uncaging signal: the source's, else the robust mean of its image (None when not finite)."""
    from gelstream.acquisition.checks import robust_mean

    value = frame.uncaging_signal if frame.uncaging_signal is not None else robust_mean(frame.image)
    return float(value) if np.isfinite(value) else None


def _seqs(rs: list[list[int]]) -> list[int]:
    """Every seq of inclusive ``[first, last]`` ranges."""
    return [s for a, b in rs for s in range(a, b + 1)]


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    scalars, _ = json_scalars(d)
    return scalars


def run_source(
    scene: Scene,
    endpoints: Endpoints,
    *,
    run_id: str,
    source: Any = None,
    stop: StopFlag | None = None,
    worker_wait_s: float = 60.0,
    keys: CurveKeys | None = None,
    resume: Any = None,
) -> dict[str, Any]:
    """Run the source stage until the frames end, the workers are lost, or ``stop`` is set.

    Parameters
    ----------
    scene : Scene
        The run's scene (its source, stream settings).
    endpoints : Endpoints
        ``work`` is bound here; ``collect`` is connected.
    run_id : str
        Identifier written into every document.
    source : FrameSource, optional
        Frames to send (default: ``open_source(scene)``).
    stop : StopFlag, optional
        Set on SIGINT/SIGTERM.
    worker_wait_s : float
        How long to wait for the first worker, s.
    resume : gelstream.stream.resume.ResumePoint, optional
        Continue a run: frames up to ``resume.prev`` are recorded already (skipped), ``resume.prev`` is
        the earlier frame of the first pair, seqs start at ``resume.next_seq`` (a block start).

    Returns
    -------
    dict
        The run-stop document sent to the aggregator.
    """
    stop = stop if stop is not None else StopFlag()
    if source is None:
        from gelstream.acquisition import open_source

        source = open_source(scene)
    check_scene_fits_frame(scene, tuple(source.shape))
    if resume is not None and resume.prev is not None and hasattr(source, "start_index"):
        source.start_index = resume.prev.index + 1  # a TIFF or synthetic source skips the recorded frames cheaply
    stage = _SourceStage(scene, endpoints, run_id=run_id, source=source, stop=stop, worker_wait_s=worker_wait_s,
                         keys=keys)
    if resume is not None:
        stage.resume = resume
        stage.dispatch.resume_at(resume.next_seq, resume.prev)
    try:
        reason = stage.loop()
    except _Stopped:
        reason = stop.reason or "interrupted"
    finally:
        stage.reader_stop.set()
        if stage.reader.is_alive():
            stage.reader.join(timeout=0.3)
    return stage.finish(reason)


class _SourceStage:
    """The sockets, the frame reader and the `Dispatcher` of one run's source."""

    def __init__(self, scene: Scene, endpoints: Endpoints, *, run_id: str, source: Any, stop: StopFlag,
                 worker_wait_s: float, keys: CurveKeys | None) -> None:
        self.scene, self.cfg, self.run_id, self.source, self.stop = scene, scene.stream, run_id, source, stop
        self.worker_wait_s = worker_wait_s
        self.ctx = zmq.Context()
        self.auth = start_authenticator(self.ctx, keys)  # with keys: only the run's peers get through
        self.router = make_socket(self.ctx, zmq.ROUTER, hwm=max(self.cfg.hwm_messages, 8), bind=endpoints.work,
                                  keys=keys)
        endpoints = endpoints.bound("work", self.router)  # port 0: report the port got
        log.info("listening: work=%s", endpoints.work)
        self.push = make_socket(self.ctx, zmq.PUSH, hwm=self.cfg.hwm_messages,
                                connect=endpoints.resolve("collect", stop=stop), keys=keys)
        self.counts: Counter = Counter()
        self.frames_q: queue.Queue = queue.Queue(maxsize=2)
        self.reader_stop = threading.Event()
        self.spill: list[Frame] = []
        self.reader = threading.Thread(target=_reader, args=(source, self.frames_q, self.reader_stop, self.spill),
                                       daemon=True, name="frames")
        # with the predictor on, a pair re-sent mid-block carries its block's frames (the same chain)
        self.dispatch: Dispatcher[Frame, bytes] = Dispatcher(block_pairs=self.cfg.block_pairs,
                                                             window=UNCONFIRMED_WINDOW,
                                                             chains=scene.piv.use_predictor)
        self.names: dict[bytes, str] = {}
        self.liveness = Liveness(self.cfg.peer_timeout_s)
        self.heartbeat = Ticker(self.cfg.heartbeat_s)
        self.outbox: deque[list[Any]] = deque()  # frames for the aggregator, in seq order
        self.shape, self.dtype = tuple(source.shape), np.dtype(source.dtype)
        self.start_parts: list[Any] = []
        self.exhausted = False
        self.end_reason = "completed"
        self.started = self.last_agg = time.monotonic()
        self.agg_ever = False
        self.ever_had_worker = False
        self.gone_since: float | None = None
        self.lost = False  # workers gone for longer than peer_timeout_s: frames go alone until one joins
        self.unanalysed: list[list[int]] = []  # seq ranges sent alone or given up (the run-stop's `unanalysed`)
        self.first_worker_at = float("inf")
        self.dealt = False  # a pair has gone out: the join wait is over (a worker lost later must not stop dealing)
        self.resume: Any = None  # a ResumePoint: frames already recorded are skipped

    # --- the loop -------------------------------------------------------------------------------
    def loop(self) -> str:
        """Turn until the run ends; returns its reason."""
        self._announce()
        self.reader.start()
        while True:
            if self.stop:
                return self.stop.reason or "interrupted"
            now = time.monotonic()
            self._control(now)
            self._dead_or_stalled(now)
            gone = self._workers_gone(now)
            if gone:
                return gone
            self._read_frames(alone=self.gone_since is not None)
            sent = self._send_pairs(now)
            self._flush_outbox()
            # ... and once the aggregator has been heard: a run shorter than the aggregator's start-up would
            # otherwise close its socket before the run-stop could be delivered (its linger ran out)
            if self.exhausted and self.dispatch.idle() and not self.outbox and self.agg_ever:
                return self.end_reason
            if now - self.last_agg > self.cfg.aggregator_timeout() + (0.0 if self.agg_ever else self.worker_wait_s) \
                    and (self.exhausted or not self.dispatch.idle() or self.outbox or self.lost):
                log.warning("the aggregator has been silent for %.1f s: stopping", now - self.last_agg)
                return "aggregator_lost"
            self._heartbeats()
            if not sent:
                self.router.poll(20)

    def _announce(self) -> None:
        src = self.source
        has_truth = bool(src.truth_meta) or self.scene.source.kind in ("synthetic", "lattice")
        start = RunStart(
            run_id=self.run_id, scene=self.scene.model_dump(mode="json"), versions=package_versions(),
            wall_time=time.time(), shape=list(self.shape), dtype=self.dtype.name, interval_s=float(src.interval_s),
            n_frames=src.n_frames, has_truth=has_truth, truth_meta=_jsonable(dict(src.truth_meta)),
        )
        desc = Descriptor(run_id=self.run_id, stream="frames", keys={
            "image": DataKey(dtype=self.dtype.name, shape=list(self.shape), units="counts", description="Raw frame."),
            "time_s": DataKey(dtype="number", shape=[], units="s", description="Time since uncaging."),
            "index": DataKey(dtype="number", shape=[], description="Source frame index."),
        })
        self.start_parts = doc_parts(start)
        for doc in (start, desc):
            if not send_or_stop(self.push, doc_parts(doc), self.stop):
                raise _Stopped

    def _control(self, now: float) -> None:
        """Credit, confirmations and heartbeats from the work socket (bounded: a flood cannot stop the frames)."""
        for _ in range(CONTROL_MESSAGES_PER_TURN):
            if not self.router.poll(0):
                return
            ident, *parts = self.router.recv_multipart(copy=False)
            ident = bytes(ident.buffer)
            msg = decode_counted(parts, self.counts, log, where="work socket")
            if msg is None or not self._of_this_run(msg.header):
                continue
            h = msg.header
            if isinstance(h, Received):  # the aggregator has these results: no longer ours to re-send
                self.last_agg, self.agg_ever = now, True
                self.dispatch.confirm(h.seqs)
            elif isinstance(h, Heartbeat) and h.sender == "aggregator":
                self.last_agg, self.agg_ever = now, True
            elif isinstance(h, Ready):
                self._ready(ident, h, now)
            elif isinstance(h, Heartbeat):
                self.liveness.saw(h.sender, now)
            else:
                self.counts["bad_unexpected_kind"] += 1
                log.warning("unexpected %s message from a worker dropped", h.kind)

    def _of_this_run(self, h: Any) -> bool:
        """Whether a control message belongs to this run; one of another run is counted and dropped.

        Only a worker's first ``ready`` (a join, no ``done_seq``) may come without the run_id: the worker
        learns it from the ``run_start`` it gets in answer (its heartbeats wait for it).
        """
        if h.run_id == self.run_id or (h.run_id == "" and isinstance(h, Ready) and h.done_seq is None):
            return True
        self.counts["bad_run_id"] += 1
        self.counts["bad_messages"] += 1
        log.warning("%s of run_id=%r in run %s dropped (bad_run_id)", h.kind, h.run_id, self.run_id)
        return False

    def _ready(self, ident: bytes, h: Ready, now: float) -> None:
        self.names[ident] = h.worker
        self.liveness.saw(h.worker, now)
        rejoined = self.dispatch.counts["workers_rejoined"]
        new = self.dispatch.ready(ident, h.credit, now, done_seq=h.done_seq)
        if self.dispatch.counts["workers_rejoined"] > rejoined:
            log.info("stalled worker %s answers again: it rejoins", h.worker)
        if new:
            try:  # the run's settings before its first pair
                self.router.send_multipart([ident, *self.start_parts], copy=False)
            except zmq.ZMQError:
                pass
            if not self.ever_had_worker:
                self.first_worker_at = now
                log.info("first worker %s ready after %.2f s", h.worker, now - self.started)
            elif self.gone_since is not None:
                log.info("worker %s joined after %.1f s without workers", h.worker, now - self.gone_since)
            self.ever_had_worker = True

    def _dead_or_stalled(self, now: float) -> None:
        for name in self.liveness.dead(now):
            self.liveness.forget(name)
            for ident in [i for i, n in self.names.items() if n == name]:
                self.names.pop(ident)
                lost = self.dispatch.lost(ident)
                log.warning("worker %s silent for %.1f s: declared dead, %d pair(s) to re-send", name,
                            self.cfg.peer_timeout_s, lost)
        for ident, n in self.dispatch.stalled(now, self.cfg.result_timeout_s):
            log.warning("worker %s returned no result for %.1f s (alive): stalled, %d pair(s) to re-send",
                        self.names.get(ident, ident), self.cfg.result_timeout_s, n)

    def _workers_gone(self, now: float) -> str | None:
        """``no_worker`` when none came within ``worker_wait_s``; workers gone for ``peer_timeout_s``: give up.

        The pending pairs are given up (their frames are recorded already) and from then on every frame is
        sent alone, to the end of the source, until a worker joins again.
        """
        if not self.ever_had_worker:
            return "no_worker" if now - self.started > self.worker_wait_s else None
        if self.dispatch.active():
            if self.lost:
                log.info("a worker is back: the pairs of the frames read from now on are analysed again")
            self.gone_since, self.lost = None, False
            return None
        if self.gone_since is None:
            self.gone_since = now
            log.warning("no worker left: reading on for %.1f s, frames recorded alone", self.cfg.peer_timeout_s)
        if not self.lost and now - self.gone_since > self.cfg.peer_timeout_s:
            self.lost = True
            given_up = self.dispatch.abandon()
            self.unanalysed = ranges(_seqs(self.unanalysed) + given_up)
            self.counts["frames_unanalysed"] += len(given_up)
            self.counts["pairs_given_up"] += len(given_up)
            log.warning("no worker for %.1f s: %d pending pair(s) given up; reading on to the end of the source, "
                        "every frame recorded alone", self.cfg.peer_timeout_s, len(given_up))
        return None

    # --- frames and pairs -----------------------------------------------------------------------
    def _read_frames(self, *, alone: bool) -> None:
        """Take frames while the flow window allows (all of them, sent alone, while no worker is left)."""
        while not self.exhausted and not self.outbox and (alone or self.dispatch.has_room()):
            try:
                item = self.frames_q.get_nowait()
            except queue.Empty:
                return
            self._take(item, alone=self.lost or (alone and not self.dispatch.has_room()))

    def _take(self, item: Any, *, alone: bool) -> None:
        if item is _END:
            self.exhausted = True
            truncated = getattr(self.source, "truncated", None)
            if truncated:  # every readable frame was sent; the file promised more
                self.end_reason = "source_truncated"
                self.counts["source_frames_promised"] = int(truncated["promised"])
                self.counts["source_frames_read"] = int(truncated["read"])
                log.warning("source truncated: %d of %d frames read", truncated["read"], truncated["promised"])
        elif isinstance(item, Exception):
            self.exhausted = True
            self.counts["source_errors"] += 1
            self.end_reason = f"source_error: {item}"
            log.error("source failed at frame %d: %s", self.dispatch.next_seq, item)
        elif self.resume is not None and self.resume.skip(item):
            pass  # recorded before the resume
        elif tuple(item.image.shape) != self.shape or item.image.dtype != self.dtype:
            self.counts["bad_frame_shape"] += 1
            log.warning("frame %d has %s%s, expected %s%s: skipped", item.index, item.image.dtype, item.image.shape,
                        self.dtype, self.shape)
        else:
            self._send_frame(item, reason="no_worker" if alone else "")

    def _send_frame(self, frame: Frame, *, reason: str) -> None:
        seq = self.dispatch.add_frame(frame, pair=not reason)
        parts = frame_parts(self.run_id, seq, frame, uncaging_signal=_signal(frame), reason=reason)
        self.outbox.append(parts)
        self.counts["frames_sent"] += 1
        self.counts["wire_bytes_frames"] += payload_nbytes(parts)
        if reason:
            self.counts["frames_unanalysed"] += 1
            if self.unanalysed and self.unanalysed[-1][1] == seq - 1:
                self.unanalysed[-1][1] = seq
            elif seq:
                self.unanalysed.append([seq, seq])

    def _flush_outbox(self) -> None:
        while self.outbox:
            try:
                self.push.send_multipart(self.outbox[0], flags=zmq.NOBLOCK, copy=False)
            except zmq.Again:  # the aggregator is behind: no new frame is read until it takes these
                return
            self.outbox.popleft()

    def _send_pairs(self, now: float) -> bool:
        if not self.dealt and len(self.dispatch.workers) < self.cfg.n_workers \
                and now - self.first_worker_at < self.cfg.join_wait_s:
            return False  # the run's other workers are starting: let them share the first blocks (only those)
        sent = False
        for s in self.dispatch.sends(now):
            parts = pair_parts(self.run_id, s.seq, s.prev, s.cur, send_prev=s.send_prev,
                               use_predictor=s.use_predictor, chain=s.chain, chain_from=s.chain_from)
            try:
                self.router.send_multipart([s.worker, *parts], copy=False)
            except zmq.ZMQError:  # EHOSTUNREACH: the worker is gone
                self._unsent(s)
                continue
            self.counts["wire_bytes_pairs"] += payload_nbytes(parts)
            sent = self.dealt = True
        return sent

    def _unsent(self, s: Send[Frame, bytes]) -> None:
        self.dispatch.unsent(s)

    def _to_every_worker(self, parts: list[Any]) -> None:
        """Send ``parts`` to every worker met, without waiting (a worker that cannot take it misses it)."""
        for ident in list(self.names):
            try:
                self.router.send_multipart([ident, *parts], copy=False, flags=zmq.NOBLOCK)
            except zmq.ZMQError:
                pass

    def _heartbeats(self) -> None:
        if not self.heartbeat.due():
            return
        hb = doc_parts(Heartbeat(run_id=self.run_id, sender="source", wall_time=time.time()))
        self._to_every_worker(hb)
        try:
            self.push.send_multipart(hb, copy=False, flags=zmq.NOBLOCK)
        except zmq.Again:
            pass

    # --- the end --------------------------------------------------------------------------------
    def finish(self, reason: str) -> dict[str, Any]:
        """Record every frame read, tell the aggregator and the workers why the run stopped, close."""
        unanalysed = self.dispatch.abandon()
        if reason == "completed" and (unanalysed or self.counts["frames_unanalysed"]):
            reason = "worker_lost"  # frames are recorded, but not every pair was analysed: never 'completed'
        while True:  # frames already read from the source but not yet sent: recorded alone
            try:
                item = self.frames_q.get_nowait()
            except queue.Empty:
                if not self.spill:
                    break
                item = self.spill.pop(0)
            if isinstance(item, Frame) and tuple(item.image.shape) == self.shape and item.image.dtype == self.dtype:
                self._send_frame(item, reason=reason)
        # a busy aggregator (opening its files, at a backlog) takes nothing for a while: wait as long as it may
        # still be alive; 2 s once stopping or when it is gone
        wait_s = 2.0 if self.stop or reason == "aggregator_lost" else self.cfg.aggregator_timeout()
        for parts in self.outbox:
            if not send_or_stop(self.push, parts, StopFlag(), timeout_s=wait_s):
                self.counts["frames_undelivered"] += 1
        if self.counts["frames_undelivered"]:
            log.warning("%d frame(s) not delivered: the aggregator took nothing for %.1f s",
                        self.counts["frames_undelivered"], wait_s)
        self.outbox.clear()
        self.counts["frames_unanalysed"] += len(unanalysed)
        for key, value in self.dispatch.counts.items():
            self.counts[key] += value
        for key, value in dict(getattr(self.source, "counts", None) or {}).items():
            self.counts[f"source_{key}"] += int(value)
        stop_doc = RunStop(
            run_id=self.run_id, reason=reason, wall_time=time.time(), counts=dict(self.counts),
            expected_seqs=self.dispatch.next_seq, unanalysed=ranges(_seqs(self.unanalysed) + unanalysed),
            truth_meta=_jsonable(dict(getattr(self.source, "truth_meta", None) or {})),
        )
        bye = doc_parts(stop_doc)
        if not send_or_stop(self.push, bye, StopFlag(), timeout_s=wait_s):
            log.warning("the run-stop was not delivered: the aggregator took nothing for %.1f s", wait_s)
        self._to_every_worker(bye)
        try:
            self.source.close()
        except Exception as err:  # closing a source must not lose the run-stop
            log.warning("closing the source failed: %s", err)
        self.push.close(linger=2000)  # deliver the run-stop
        self.router.close(linger=500)
        if self.auth is not None:
            self.auth.stop()
        self.ctx.term()
        log.info("run %s stopped: %s (%s)", self.run_id, reason, dict(self.counts))
        return stop_doc.model_dump(mode="json")


class _Stopped(GelstreamError):
    """Internal: a stop request interrupted a blocking send."""


__all__ = ["run_source"]
