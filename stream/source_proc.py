"""The source stage: reads frames, hands out pairs to workers with credit, tells the aggregator.

Work unit: the source sends each pair (i-1, i) whole — both images — to one
worker, so workers are stateless and any number of them can share a run
(each frame travels twice; measured in ``tools/bench_stream.py``). The first
frame has no pair: it goes straight to the aggregator as a ``frame`` document.

Handshake and losslessness: a worker announces itself with ``ready`` and a
credit; a pair goes only to a worker holding credit, so a late worker loses
nothing (the source waits ``worker_wait_s`` for the first one) and nothing
waits in a socket queue beyond the credit. A worker returns one credit per
finished pair. A pair stays the source's until the aggregator confirms it has
it (``received``, sent by the aggregator to this ROUTER): a worker silent for
``peer_timeout_s`` is dead, and every pair it held that the aggregator has not
confirmed (results still queued in its socket included) goes to another
worker; if none is left the run ends, reason ``worker_lost``, and those frames
go to the aggregator alone so that every frame read so far is recorded.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import Counter, deque
from typing import Any

import numpy as np
import zmq

from gelstream.errors import GelstreamError

from .curve import CurveKeys, start_authenticator
from .frame import Frame
from .messages import (
    DataKey,
    Descriptor,
    FrameHeader,
    Heartbeat,
    PairHeader,
    Ready,
    Received,
    RunStart,
    RunStop,
    buffer_specs,
    encode,
    json_scalars,
)
from .scene import Scene, check_scene_fits_frame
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


def _frame_parts(run_id: str, seq: int, frame: Frame, *, reason: str) -> list[Any]:
    scalars, truth_arrays = json_scalars(frame.truth)
    named = [("image", frame.image), *truth_arrays]
    header = FrameHeader(
        run_id=run_id, seq=seq, index=frame.index, time_s=frame.time_s, wall_time=frame.wall_time or time.time(),
        truth=scalars, reason=reason, buffers=buffer_specs(named), uncaging_signal=_signal(frame),
    )
    return encode(header, [a for _, a in named])


def _pair_parts(run_id: str, seq: int, prev: Frame, cur: Frame) -> list[Any]:
    scalars, truth_arrays = json_scalars(cur.truth)
    named = [("image", cur.image), ("prev_image", prev.image), *truth_arrays]
    header = PairHeader(
        run_id=run_id, seq=seq, index=cur.index, time_s=cur.time_s, wall_time=cur.wall_time or time.time(),
        truth=scalars, buffers=buffer_specs(named), prev_index=prev.index, prev_time_s=prev.time_s,
        uncaging_signal=_signal(cur),
    )
    return encode(header, [a for _, a in named])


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
        the earlier frame of the first pair, seqs start at ``resume.next_seq``.

    Returns
    -------
    dict
        The run-stop document sent to the aggregator.
    """
    stop = stop if stop is not None else StopFlag()
    cfg = scene.stream
    if source is None:
        from gelstream.acquisition import open_source

        source = open_source(scene)
    check_scene_fits_frame(scene, tuple(source.shape))
    if resume is not None and resume.prev is not None and hasattr(source, "start_index"):
        source.start_index = resume.prev.index + 1  # a TIFF or synthetic source skips the recorded frames cheaply
    ctx = zmq.Context()
    auth = start_authenticator(ctx, keys)  # with keys: only the run's peers get through the handshake
    router = make_socket(ctx, zmq.ROUTER, hwm=max(cfg.hwm_messages, 8), bind=endpoints.work, keys=keys)
    endpoints = endpoints.bound("work", router)  # port 0: report the port got
    log.info("listening: work=%s", endpoints.work)
    push = make_socket(ctx, zmq.PUSH, hwm=cfg.hwm_messages, connect=endpoints.resolve("collect", stop=stop),
                       keys=keys)  # fmt: skip
    counts: Counter = Counter()
    frames_q: queue.Queue = queue.Queue(maxsize=2)
    reader_stop = threading.Event()
    spill: list[Frame] = []
    reader = threading.Thread(target=_reader, args=(source, frames_q, reader_stop, spill), daemon=True,
                              name="frames")
    credit: dict[bytes, int] = {}
    outstanding: dict[bytes, dict[int, tuple[Frame, Frame]]] = {}
    names: dict[bytes, str] = {}
    requeue: deque[tuple[int, Frame, Frame]] = deque()
    held_by: dict[int, bytes] = {}  # seq -> worker holding it, until the aggregator confirms it
    liveness = Liveness(cfg.peer_timeout_s)
    heartbeat = Ticker(cfg.heartbeat_s)
    shape, dtype = tuple(source.shape), np.dtype(source.dtype)
    reason = "completed"
    seq = 0 if resume is None else resume.next_seq
    prev: Frame | None = None if resume is None else resume.prev
    try:
        has_truth = bool(source.truth_meta) or scene.source.kind in ("synthetic", "lattice")
        start = RunStart(
            run_id=run_id, scene=scene.model_dump(mode="json"), versions=package_versions(), wall_time=time.time(),
            shape=list(shape), dtype=dtype.name, interval_s=float(source.interval_s), n_frames=source.n_frames,
            has_truth=has_truth, truth_meta=_jsonable(dict(source.truth_meta)),
        )
        desc = Descriptor(
            run_id=run_id, stream="frames",
            keys={
                "image": DataKey(dtype=dtype.name, shape=list(shape), units="counts", description="Raw frame."),
                "time_s": DataKey(dtype="number", shape=[], units="s", description="Time since uncaging."),
                "index": DataKey(dtype="number", shape=[], description="Source frame index."),
            },
        )
        for doc in (start, desc):
            if not send_or_stop(push, encode(doc), stop):
                raise _Stopped
        reader.start()
        exhausted = False
        started = time.monotonic()
        last_agg = started
        agg_ever = False

        ever_had_worker = False
        while True:
            if stop:
                reason = stop.reason or "interrupted"
                break
            now = time.monotonic()
            # incoming: credit, acks, heartbeats
            for _ in range(CONTROL_MESSAGES_PER_TURN):  # bounded: a flood cannot stop the frames
                if not router.poll(0):
                    break
                ident, *parts = router.recv_multipart(copy=False)
                ident = bytes(ident.buffer)
                msg = decode_counted(parts, counts, log, where="work socket")
                if msg is None:
                    continue
                h = msg.header
                if isinstance(h, Received):  # the aggregator has these: no longer ours to re-send
                    last_agg, agg_ever = now, True
                    for s in h.seqs:
                        holder = held_by.pop(s, None)
                        if holder is not None and outstanding.get(holder, {}).pop(s, None) is not None:
                            counts["pairs_confirmed"] += 1
                    if requeue and h.seqs:
                        got = set(h.seqs)
                        requeue = deque(t for t in requeue if t[0] not in got)
                    continue
                if isinstance(h, Heartbeat) and h.sender == "aggregator":
                    last_agg, agg_ever = now, True
                    continue
                if isinstance(h, Ready):
                    worker = ident
                    names[worker] = h.worker
                    credit[worker] = credit.get(worker, 0) + h.credit
                    outstanding.setdefault(worker, {})
                    if h.done_seq is not None:
                        counts["pairs_done"] += 1
                    liveness.saw(h.worker, now)
                    if not ever_had_worker:
                        log.info("first worker %s ready after %.2f s", h.worker, now - started)
                    ever_had_worker = True
                elif isinstance(h, Heartbeat):
                    liveness.saw(h.sender, now)
                else:
                    counts["bad_unexpected_kind"] += 1
                    log.warning("unexpected %s message from a worker dropped", h.kind)
            # dead workers: re-send their pairs
            for name in liveness.dead(now):
                liveness.forget(name)
                for ident in [i for i, n in names.items() if n == name]:
                    lost = outstanding.pop(ident, {})
                    for s in lost:
                        held_by.pop(s, None)
                    credit.pop(ident, None)
                    names.pop(ident, None)
                    for s, (a, b) in sorted(lost.items()):
                        requeue.append((s, a, b))
                    counts["workers_lost"] += 1
                    log.warning("worker %s silent for %.1f s: declared dead, %d pair(s) to re-send",
                                name, cfg.peer_timeout_s, len(lost))
            if ever_had_worker and not credit and not any(outstanding.values()) and not names:
                reason = "worker_lost"
                break
            if not ever_had_worker and now - started > worker_wait_s:
                reason = "no_worker"
                break
            # hand out work to workers holding credit
            sent_any = False
            for ident in sorted(credit, key=lambda i: -credit[i]):
                while credit.get(ident, 0) > 0:
                    if requeue:
                        s, a, b = requeue.popleft()
                        counts["resent_pairs"] += 1
                    else:
                        if exhausted:
                            break
                        oldest = min(min(held_by, default=seq), min((t[0] for t in requeue), default=seq))
                        if seq - oldest >= UNCONFIRMED_WINDOW:
                            break  # flow control: wait for the aggregator to confirm the oldest pairs
                        try:
                            item = frames_q.get_nowait()
                        except queue.Empty:
                            break
                        if item is _END:
                            exhausted = True
                            truncated = getattr(source, "truncated", None)
                            if truncated:  # every readable frame was sent; the file promised more
                                reason = "source_truncated"
                                counts["source_frames_promised"] = int(truncated["promised"])
                                counts["source_frames_read"] = int(truncated["read"])
                                log.warning("source truncated: %d of %d frames read", truncated["read"],
                                            truncated["promised"])
                            break
                        if isinstance(item, Exception):
                            exhausted = True
                            counts["source_errors"] += 1
                            reason = f"source_error: {item}"
                            log.error("source failed at frame %d: %s", seq, item)
                            break
                        frame: Frame = item
                        if resume is not None and resume.skip(frame):
                            continue  # recorded before the resume
                        if tuple(frame.image.shape) != shape or frame.image.dtype != dtype:
                            counts["bad_frame_shape"] += 1
                            log.warning("frame %d has %s%s, expected %s%s: skipped", frame.index,
                                        frame.image.dtype, frame.image.shape, dtype, shape)
                            continue
                        if prev is None:
                            if not send_or_stop(push, _frame_parts(run_id, seq, frame, reason="first"), stop):
                                raise _Stopped
                            counts["frames_sent"] += 1
                            prev, seq = frame, seq + 1
                            continue
                        s, a, b = seq, prev, frame
                        prev, seq = frame, seq + 1
                        counts["frames_sent"] += 1
                        counts["pairs_dispatched"] += 1
                    try:
                        router.send_multipart([ident, *_pair_parts(run_id, s, a, b)], copy=False)
                    except zmq.ZMQError:  # EHOSTUNREACH: the worker is gone
                        requeue.appendleft((s, a, b))
                        credit[ident] = 0
                        break
                    credit[ident] -= 1
                    outstanding[ident][s] = (a, b)
                    held_by[s] = ident
                    sent_any = True
            if exhausted and not requeue and not any(outstanding.values()):
                break
            if now - last_agg > 3 * cfg.peer_timeout_s + (0.0 if agg_ever else worker_wait_s) and (
                    exhausted or any(outstanding.values())):
                reason = "aggregator_lost"
                log.warning("the aggregator has been silent for %.1f s: stopping", now - last_agg)
                break
            if heartbeat.due():
                hb = encode(Heartbeat(run_id=run_id, sender="source", wall_time=time.time()))
                for ident in list(names):
                    try:
                        router.send_multipart([ident, *hb], copy=False, flags=zmq.NOBLOCK)
                    except zmq.ZMQError:
                        pass
                try:
                    push.send_multipart(hb, copy=False, flags=zmq.NOBLOCK)
                except zmq.Again:
                    pass
            if not sent_any:
                router.poll(20)
    except _Stopped:
        reason = stop.reason or "interrupted"
    finally:
        reader_stop.set()
        if reader.is_alive():
            reader.join(timeout=0.3)
    # frames read but not analysed travel alone, so they are recorded
    leftovers = sorted([*requeue, *((s, a, b) for d in outstanding.values() for s, (a, b) in d.items())],
                       key=lambda t: t[0])
    unsent = [b for _s, _a, b in leftovers]
    seqs = [s for s, _a, _b in leftovers]
    while True:  # frames already read from the source but not yet handed out
        try:
            item = frames_q.get_nowait()
        except queue.Empty:
            if not spill:
                break
            item = spill.pop(0)
        if isinstance(item, Frame) and tuple(item.image.shape) == shape and item.image.dtype == dtype:
            unsent.append(item)
            seqs.append(seq)
            seq += 1
            counts["frames_sent"] += 1
    for s, b in zip(seqs, unsent, strict=True):
        if send_or_stop(push, _frame_parts(run_id, s, b, reason=reason), StopFlag(), timeout_s=2.0):
            counts["frames_unanalysed"] += 1
    for key, value in dict(getattr(source, "counts", None) or {}).items():
        counts[f"source_{key}"] += int(value)
    stop_doc = RunStop(
        run_id=run_id, reason=reason, wall_time=time.time(), counts=dict(counts), expected_seqs=seq,
        truth_meta=_jsonable(dict(getattr(source, "truth_meta", None) or {})),
    )
    send_or_stop(push, encode(stop_doc), StopFlag(), timeout_s=2.0)
    bye = encode(stop_doc)
    for ident in list(names):
        try:
            router.send_multipart([ident, *bye], copy=False, flags=zmq.NOBLOCK)
        except zmq.ZMQError:
            pass
    try:
        source.close()
    except Exception as err:  # closing a source must not lose the run-stop
        log.warning("closing the source failed: %s", err)
    push.close(linger=2000)  # deliver the run-stop
    router.close(linger=500)
    if auth is not None:
        auth.stop()
    ctx.term()
    log.info("run %s stopped: %s (%s)", run_id, reason, dict(counts))
    return stop_doc.model_dump(mode="json")


class _Stopped(GelstreamError):
    """Internal: a stop request interrupted a blocking send."""


__all__ = ["run_source"]
