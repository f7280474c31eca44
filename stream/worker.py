"""The worker stage: PIV of each pair it is given, result pushed to the aggregator.

A worker connects a DEALER to the source's ``work`` endpoint and announces a
credit with ``ready``; after each pair it pushes the result (the field plus
the later frame's image, so the aggregator can record the frame and segment
the gel) and returns one credit with the pair's ``seq`` as acknowledgement.
Heartbeats go from a thread on their own socket, so a long PIV never makes a
live worker look dead. A worker exits on the source's run-stop, when the
source is silent for ``peer_timeout_s``, or on SIGINT/SIGTERM.
"""

from __future__ import annotations

import os
import socket as pysocket
import threading
import time
from collections import Counter
from typing import Any

import numpy as np
import zmq

from gelstream.analysis.piv import piv
from gelstream.analysis.vectorfield import VectorField

from .curve import CurveKeys
from .messages import (
    FrameHeader,
    Heartbeat,
    Message,
    PairHeader,
    Ready,
    ResultHeader,
    RunStop,
    buffer_specs,
    encode,
)
from .scene import Scene
from .sockets import Endpoints, Liveness, make_socket
from .stage import StopFlag, decode_counted, send_or_stop, stage_logger

log = stage_logger("worker")


def default_worker_id() -> str:
    """``worker-<host>-<pid>``."""
    return f"worker-{pysocket.gethostname()}-{os.getpid()}"


def piv_options(scene: Scene) -> dict[str, Any]:
    """Keyword options for `gelstream.analysis.piv.piv` from the scene (only those it sets)."""
    opts: dict[str, Any] = {"preset": scene.piv.preset}
    if scene.piv.engine is not None:
        opts["engine"] = scene.piv.engine
    if scene.piv.window_px is not None:
        opts["window_px"] = scene.piv.window_px
    return opts


def roi_slices(scene: Scene, shape: tuple[int, int]) -> tuple[slice, slice]:
    """Row and column slices of the scene's ROI (the whole frame without one)."""
    roi = scene.roi
    if roi is None:
        return slice(0, shape[0]), slice(0, shape[1])
    return slice(roi.y0_px, roi.y1_px or shape[0]), slice(roi.x0_px, roi.x1_px or shape[1])


def analyse_pair(
    prev: np.ndarray, cur: np.ndarray, *, scene: Scene, predictor: VectorField | None = None
) -> tuple[VectorField, int, bool]:
    """PIV of one pair inside the scene's ROI, with grid coordinates in full-frame px.

    Returns
    -------
    field : VectorField
    nonfinite_px : int
        Non-finite pixels in the two frames (PIV sees them as 0).
    blank : bool
        One frame is constant (nothing to correlate; the field comes back invalid).
    """
    rows, cols = roi_slices(scene, cur.shape)
    a, b = prev[rows, cols], cur[rows, cols]
    nonfinite = 0
    if a.dtype.kind == "f":
        nonfinite = int((~np.isfinite(a)).sum() + (~np.isfinite(b)).sum())
    blank = any(np.nanmin(x) == np.nanmax(x) if np.isfinite(x).any() else True for x in (a, b))
    opts = piv_options(scene)
    if predictor is not None and scene.piv.use_predictor:
        opts["predictor"] = predictor
    field = piv(a, b, **opts)
    if rows.start or cols.start:
        field = VectorField(
            x=(field.x + cols.start).astype(np.float32), y=(field.y + rows.start).astype(np.float32),
            u=field.u, v=field.v, valid=field.valid, quality=field.quality, settings=field.settings,
        )
    return field, nonfinite, bool(blank)


def _result_parts(msg: Message, field: VectorField, *, worker: str, timings: dict[str, float],
                  nonfinite: int, blank: bool) -> list[Any]:
    h: PairHeader = msg.header
    truth_arrays = [(n, a) for n, a in msg.arrays.items() if n.startswith("truth.")]
    named = [
        ("image", msg.arrays["image"]), ("x", np.asarray(field.x, np.float32)), ("y", np.asarray(field.y, np.float32)),
        ("u", np.asarray(field.u, np.float32)), ("v", np.asarray(field.v, np.float32)),
        ("valid", np.asarray(field.valid, bool)), ("quality", np.asarray(field.quality, np.float32)), *truth_arrays,
    ]
    settings = {k: v for k, v in field.settings.items() if isinstance(v, (str, int, float, bool)) or v is None}
    header = ResultHeader(
        run_id=h.run_id, seq=h.seq, index=h.index, time_s=h.time_s, wall_time=h.wall_time, worker=worker,
        settings=settings, timings_s=timings, nonfinite_px=nonfinite, blank=blank, truth=h.truth,
        uncaging_signal=h.uncaging_signal,
        buffers=buffer_specs(named, units={"x": "px", "y": "px", "u": "px/frame", "v": "px/frame"}),
    )
    return encode(header, [a for _, a in named])


def _frame_only_parts(msg: Message, *, reason: str) -> list[Any]:
    h: PairHeader = msg.header
    named = [(n, a) for n, a in msg.arrays.items() if n == "image" or n.startswith("truth.")]
    header = FrameHeader(run_id=h.run_id, seq=h.seq, index=h.index, time_s=h.time_s, wall_time=h.wall_time,
                         truth=h.truth, reason=reason, buffers=buffer_specs(named),
                         uncaging_signal=h.uncaging_signal)
    return encode(header, [a for _, a in named])


def _heartbeats(ctx: zmq.Context, endpoint: str, worker: str, period_s: float, done: threading.Event,
                run_id: list[str], keys: CurveKeys | None = None) -> None:
    sock = make_socket(ctx, zmq.DEALER, hwm=2, connect=endpoint, identity=f"{worker}.hb".encode(), keys=keys)
    try:
        while not done.wait(period_s):
            try:
                sock.send_multipart(encode(Heartbeat(run_id=run_id[0], sender=worker, wall_time=time.time())),
                                    flags=zmq.NOBLOCK)
            except zmq.Again:
                pass
            while sock.poll(0):
                sock.recv_multipart()  # the source's heartbeats to this identity: not needed here
    finally:
        sock.close(0)


def run_worker(
    scene: Scene,
    endpoints: Endpoints,
    *,
    worker_id: str | None = None,
    credit: int = 2,
    stop: StopFlag | None = None,
    first_contact_s: float = 120.0,
    keys: CurveKeys | None = None,
) -> dict[str, int]:
    """Run a worker until the source says stop, goes silent, or ``stop`` is set.

    Parameters
    ----------
    scene : Scene
        PIV settings, ROI, stream settings.
    endpoints : Endpoints
        ``work`` and ``collect`` are connected.
    worker_id : str, optional
        Identity (default ``worker-<host>-<pid>``).
    credit : int
        Pairs the worker may hold at once (prefetch).
    first_contact_s : float
        How long to wait for the source before giving up, s.

    Returns
    -------
    dict
        Counters (pairs done, bad messages).
    """
    stop = stop if stop is not None else StopFlag()
    worker = worker_id or default_worker_id()
    cfg = scene.stream
    endpoints = endpoints.resolved(timeout_s=first_contact_s, stop=stop)  # port 0: the ports the binders got
    ctx = zmq.Context()
    dealer = make_socket(ctx, zmq.DEALER, hwm=max(cfg.hwm_messages, credit + 2), connect=endpoints.work,
                         identity=worker.encode(), keys=keys)
    push = make_socket(ctx, zmq.PUSH, hwm=cfg.hwm_messages, connect=endpoints.collect, keys=keys)
    run_id = [""]
    done = threading.Event()
    hb = threading.Thread(target=_heartbeats, args=(ctx, endpoints.work, worker, cfg.heartbeat_s, done, run_id, keys),
                          daemon=True, name="heartbeat")
    hb.start()
    counts: Counter = Counter()
    liveness = Liveness(cfg.peer_timeout_s)
    started = time.monotonic()
    contact = False
    last_field: tuple[int, VectorField] | None = None
    graceful = False
    dealer.send_multipart(encode(Ready(run_id="", worker=worker, credit=credit)))
    try:
        while not stop:
            if not dealer.poll(100):
                now = time.monotonic()
                if contact and liveness.dead(now):
                    log.warning("%s: source silent for %.1f s: exiting", worker, cfg.peer_timeout_s)
                    break
                if not contact and now - started > first_contact_s:
                    log.warning("%s: no source after %.0f s: exiting", worker, first_contact_s)
                    break
                continue
            msg = decode_counted(dealer.recv_multipart(copy=False), counts, log, where=f"{worker} work socket")
            liveness.saw("source")
            contact = True
            if msg is None:
                continue
            h = msg.header
            run_id[0] = h.run_id
            if isinstance(h, RunStop):
                graceful = True
                break
            if not isinstance(h, PairHeader):
                continue
            t0 = time.perf_counter()
            predictor = last_field[1] if last_field is not None and last_field[0] == h.seq - 1 else None
            try:
                field, nonfinite, blank = analyse_pair(msg.arrays["prev_image"], msg.arrays["image"],
                                                       scene=scene, predictor=predictor)
            except Exception as err:  # one bad pair must not stop the run: the frame goes on alone, recorded
                counts["piv_errors"] += 1
                log.error("%s: PIV of pair seq=%d (frame %d) failed: %s: %s", worker, h.seq, h.index,
                          type(err).__name__, err)
                if not send_or_stop(push, _frame_only_parts(msg, reason="piv_error"), stop,
                                    timeout_s=max(30.0, 3 * cfg.peer_timeout_s)):
                    break
                dealer.send_multipart(encode(Ready(run_id=h.run_id, worker=worker, credit=1, done_seq=h.seq)))
                continue
            t_piv = time.perf_counter() - t0
            last_field = (h.seq, field)
            parts = _result_parts(msg, field, worker=worker, nonfinite=nonfinite, blank=blank,
                                  timings={"piv_s": t_piv, "queue_s": max(0.0, time.time() - h.wall_time - t_piv)})
            if not send_or_stop(push, parts, stop, timeout_s=max(30.0, 3 * cfg.peer_timeout_s)):
                if not stop:
                    log.error("%s: the aggregator took no result for %.0f s: exiting", worker,
                              max(30.0, 3 * cfg.peer_timeout_s))
                break
            counts["pairs_done"] += 1
            dealer.send_multipart(encode(Ready(run_id=h.run_id, worker=worker, credit=1, done_seq=h.seq)))
    finally:
        done.set()
        hb.join(timeout=2)
        push.close(linger=2000 if graceful else 500)  # deliver the last results, briefly if stopped
        dealer.close(0)
        ctx.term()
    log.info("%s stopped (%s): %s", worker, "run stop" if graceful else (stop.reason or "source gone"), dict(counts))
    return dict(counts)
