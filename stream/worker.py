"""The worker stage: PIV of each pair it is given, result pushed to the aggregator.

A worker connects a DEALER to the source's ``work`` endpoint and announces a
credit with ``ready``. The source answers with the run's ``run_start`` (the PIV
settings and ROI of the run, whatever this worker's own scene says), then pairs.
After each pair it pushes the result (only the field and its diagnostics: the
aggregator has the frames from the source) and returns one credit with the
pair's ``seq`` as acknowledgement. It keeps the later image and the field of
the pair it did last: the source sends the next pair of a block without
``prev_image``, and with ``use_predictor`` (see `stream.dispatch`).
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
from gelstream.contract.scene import Scene, StreamConfig, scene_from_dict
from gelstream.errors import GelstreamError, ProtocolError

from .codec import Pair, doc_parts, field_parts, pair_from
from .curve import CurveKeys
from .messages import Heartbeat, Message, PairHeader, Ready, RunStart, RunStop, encode
from .sockets import Endpoints, Liveness, make_socket
from .stage import StopFlag, count_bad, decode_counted, profiled, send_or_stop, stage_logger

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
    prev: np.ndarray, cur: np.ndarray, *, scene: Scene, predictor: VectorField | None = None,
    threads: int | None = None,
) -> tuple[VectorField, int, bool]:
    """PIV of one pair inside the scene's ROI, with grid coordinates in full-frame px.

    ``threads``: the PIV's threads (its ``workers`` setting: scipy.fft and the numba kernels); None keeps
    the preset's. The field does not depend on it.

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
    if threads is not None:
        opts["workers"] = max(1, int(threads))
    if predictor is not None and scene.piv.use_predictor:
        opts["predictor"] = predictor
    field = piv(a, b, **opts)
    if rows.start or cols.start:
        field = VectorField(
            x=(field.x + cols.start).astype(np.float32), y=(field.y + rows.start).astype(np.float32),
            u=field.u, v=field.v, valid=field.valid, quality=field.quality, settings=field.settings,
        )
    return field, nonfinite, bool(blank)


class PairAnalyser:
    """PIV of each pair with the run's settings, keeping the later image and the field of the pair done last.

    A pair that follows the last one on this worker comes without ``prev_image`` (the image kept is
    used) and, off a block start, with ``use_predictor`` (the field kept seeds the PIV). ``threads``: the
    PIV's threads (None: the preset's, every core); a pipeline gives each local worker its share.
    """

    def __init__(self, scene: Scene, *, threads: int | None = None) -> None:
        self.scene = scene
        self.threads = threads
        self.last_image: tuple[int, np.ndarray] | None = None
        self.last_field: tuple[int, VectorField] | None = None

    def analyse(self, pair: Pair) -> tuple[VectorField | None, dict[str, Any]]:
        """The field of a pair (None when it fails) and the result's diagnostics (``nonfinite_px``, ``blank``,
        ``error``).

        A pair with a ``chain`` (re-sent mid-block) first recomputes its block's pairs ``chain_from ..
        seq - 1`` exactly as the block's worker did (the first without predictor, each next seeded by the
        one before), so that its predictor is the field an uninterrupted run gives it.
        """
        if pair.chain is not None and pair.chain_from is not None:
            images = [*pair.chain, pair.prev_image]
            for i, seq in enumerate(range(pair.chain_from, pair.seq)):
                self.analyse(Pair(seq=seq, index=-1, time_s=0.0, wall_time=0.0, prev_index=-1, prev_time_s=0.0,
                                  image=images[i + 1], prev_image=images[i], use_predictor=i > 0))
        prev = pair.prev_image
        if prev is None and self.last_image is not None and self.last_image[0] == pair.seq - 1:
            prev = self.last_image[1]
        self.last_image = (pair.seq, pair.image)
        if prev is None:
            self.last_field = None
            return None, {"error": f"missing_prev_image: this worker does not hold frame seq={pair.seq - 1}"}
        predictor = None
        if pair.use_predictor and self.last_field is not None and self.last_field[0] == pair.seq - 1:
            predictor = self.last_field[1]
        try:
            field, nonfinite, blank = analyse_pair(prev, pair.image, scene=self.scene, predictor=predictor,
                                                   threads=self.threads)
        except Exception as err:  # one bad pair must not stop the run: its frame is recorded without a field
            self.last_field = None
            return None, {"error": f"piv_error: {type(err).__name__}: {err}"}
        self.last_field = (pair.seq, field)
        return field, {"nonfinite_px": nonfinite, "blank": blank}


def _limit_threads(worker: str, threads: int) -> None:
    """At most ``threads`` threads in this thread's numba parallel regions (never more than numba has)."""
    import numba

    n = max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n)
    log.info("%s: PIV kernels on %d thread(s)", worker, n)


def _warm_up(worker: str) -> None:
    """`gelstream.analysis.warm_up` (every kernel loaded, the thread pool started), logged; never raises."""
    from gelstream.analysis import warm_up

    try:
        log.info("%s: PIV kernels warm in %.2f s", worker, warm_up())
    except Exception as err:  # the first pair then pays for it, as before
        log.warning("%s: warming the PIV kernels failed: %s", worker, err)


def _heartbeats(ctx: zmq.Context, endpoint: str, worker: str, period_s: float, done: threading.Event,
                run_id: list[str], keys: CurveKeys | None = None) -> None:
    sock = make_socket(ctx, zmq.DEALER, hwm=2, connect=endpoint, identity=f"{worker}.hb".encode(), keys=keys)
    try:
        while not done.wait(period_s):
            if not run_id[0]:
                continue  # not in a run yet: the source checks the run_id of every heartbeat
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
    scene: Scene | None,
    endpoints: Endpoints,
    *,
    worker_id: str | None = None,
    credit: int | None = None,
    stop: StopFlag | None = None,
    first_contact_s: float | None = None,
    keys: CurveKeys | None = None,
    threads: int | None = None,
) -> dict[str, int]:
    """Run a worker until the source says stop, goes silent, or ``stop`` is set.

    Parameters
    ----------
    scene : Scene, optional
        Only its stream settings are used before the run starts (default: `StreamConfig()`); the PIV
        settings and the ROI come from the run's ``run_start``, which the source sends first.
    endpoints : Endpoints
        ``work`` and ``collect`` are connected.
    worker_id : str, optional
        Identity (default ``worker-<host>-<pid>``).
    credit : int, optional
        Pairs the worker may hold at once (default: ``stream.worker_credit``).
    first_contact_s : float, optional
        How long to wait for the source before giving up, s (default: the scene's `Scene.first_contact_s`).
    threads : int, optional
        Threads of the PIV's parallel (numba) kernels (default: every core). A pipeline gives each of its
        local workers its share of the cores: two workers each running two threads on two cores spend
        their time waiting for each other's threads at every parallel region.

    Returns
    -------
    dict
        Counters (pairs done, bad messages).
    """
    stage = _WorkerStage(scene, endpoints, worker_id=worker_id, credit=credit, stop=stop, keys=keys,
                         first_contact_s=first_contact_s, threads=threads)
    try:
        with profiled(stage.worker):
            stage.loop()
    finally:
        stage.close()
    return dict(stage.counts)


class _WorkerStage:
    """The sockets and the receive loop of one worker."""

    def __init__(self, scene: Scene | None, endpoints: Endpoints, *, worker_id: str | None, credit: int | None,
                 stop: StopFlag | None, keys: CurveKeys | None, first_contact_s: float | None,
                 threads: int | None = None) -> None:
        self.stop = stop if stop is not None else StopFlag()
        self.worker = worker_id or default_worker_id()
        # numba's count is per thread: applied in this (the PIV's) thread before the first pair, and given to
        # every PIV as its ``workers`` (piv sets the kernels' threads from it, `analysis.kernels.kernel_threads`)
        self.threads = threads
        self._threads_set = False
        self.cfg = scene.stream if scene is not None else StreamConfig()
        self.credit = credit or self.cfg.worker_credit
        self.first_contact_s = first_contact_s if first_contact_s is not None else (
            scene.first_contact_s() if scene is not None else self.cfg.start_up_s + 2 * self.cfg.peer_timeout_s)
        # port 0: the ports the binders got
        endpoints = endpoints.resolved(timeout_s=self.first_contact_s, stop=self.stop)
        self.ctx = zmq.Context()
        self.dealer = make_socket(self.ctx, zmq.DEALER, hwm=max(self.cfg.hwm_messages, self.credit + 2),
                                  connect=endpoints.work, identity=self.worker.encode(), keys=keys)
        self.push = make_socket(self.ctx, zmq.PUSH, hwm=self.cfg.hwm_messages, connect=endpoints.collect, keys=keys)
        self.run_id = [""]
        self.done = threading.Event()
        self.hb = threading.Thread(target=_heartbeats, daemon=True, name="heartbeat", args=(
            self.ctx, endpoints.work, self.worker, self.cfg.heartbeat_s, self.done, self.run_id, keys))
        self.counts: Counter = Counter()
        self.analyser: PairAnalyser | None = None
        self.graceful = False
        # numba's cache loads and its thread pool starts while the worker waits for its first pair
        self.warm = threading.Thread(target=_warm_up, args=(self.worker,), daemon=True, name="numba-warm-up")

    def loop(self) -> None:
        """Announce the credit, then take documents until the run stops or the source is gone."""
        self.hb.start()
        self.warm.start()
        liveness = Liveness(self.cfg.peer_timeout_s)
        started, contact, rejoined = time.monotonic(), False, False
        self.dealer.send_multipart(doc_parts(Ready(run_id="", worker=self.worker, credit=self.credit)))
        while not self.stop:
            if not self.dealer.poll(100):
                now = time.monotonic()
                if contact and liveness.dead(now):
                    if self.run_id[0] and not rejoined:  # stopped or cut off so long that the source forgot it
                        rejoined = True
                        log.warning("%s: source silent for %.1f s: asking to join again", self.worker,
                                    self.cfg.peer_timeout_s)
                        self.dealer.send_multipart(doc_parts(Ready(run_id=self.run_id[0], worker=self.worker,
                                                                   credit=self.credit)))
                        liveness.saw("source")  # one more peer_timeout_s for an answer
                        continue
                    log.warning("%s: source silent for %.1f s: exiting", self.worker, self.cfg.peer_timeout_s)
                    return
                if not contact and now - started > self.first_contact_s:
                    log.warning("%s: no source after %.0f s: exiting", self.worker, self.first_contact_s)
                    return
                continue
            msg = decode_counted(self.dealer.recv_multipart(copy=False), self.counts, log,
                                 where=f"{self.worker} work socket")
            if msg is None:
                continue
            h = msg.header
            if isinstance(h, RunStart) and not self.run_id[0]:
                self.run_id[0] = h.run_id  # this worker's run from now on
                self._start(h)
            elif isinstance(h, RunStart) and h.run_id == self.run_id[0]:
                pass  # the source greets a worker it had declared dead once more: same run, same settings
            elif self.run_id[0] and h.run_id != self.run_id[0]:
                self.counts["bad_run_id"] += 1
                self.counts["bad_messages"] += 1
                log.warning("%s: %s of run_id=%r dropped (bad_run_id): this worker is in run %r", self.worker,
                            h.kind, h.run_id, self.run_id[0])
                continue  # another run's messages keep no source alive
            liveness.saw("source")
            contact, rejoined = True, False
            if isinstance(h, RunStop):
                self.graceful = True
                return
            if isinstance(h, PairHeader) and not self._pair(msg):
                return

    def _start(self, start: RunStart) -> None:
        try:
            scene = scene_from_dict(start.scene, origin=f"run_start {start.run_id}")
        except GelstreamError as err:
            self.counts["bad_run_start"] += 1
            log.error("%s: the run's scene is not valid here: %s", self.worker, err)
            return
        self.analyser = PairAnalyser(scene, threads=self.threads)
        log.info("%s: run %s, PIV %s", self.worker, start.run_id, piv_options(scene))

    def _pair(self, msg: Message) -> bool:
        """Analyse one pair, push its result, return a credit; False when the aggregator takes nothing."""
        try:
            pair = pair_from(msg)
        except ProtocolError as err:
            count_bad(err, self.counts, log, where=f"{self.worker} work socket")
            return True
        if self.warm.is_alive():  # never two PIVs at once (numba's workqueue pool is not thread-safe)
            self.warm.join()
        if self.threads is not None and not self._threads_set:
            _limit_threads(self.worker, self.threads)
            self._threads_set = True
        t0 = time.perf_counter()
        if self.analyser is None:
            field, diag = None, {"error": "no_run_start: the pair came before the run's settings"}
        else:
            field, diag = self.analyser.analyse(pair)
        t_piv = time.perf_counter() - t0
        if field is None:
            self.counts["piv_errors"] += 1
            log.error("%s: PIV of pair seq=%d (frame %d) failed: %s", self.worker, pair.seq, pair.index,
                      diag["error"])
        timings = {"piv_s": t_piv, "queue_s": max(0.0, time.time() - pair.wall_time - t_piv)}
        parts = field_parts(self.run_id[0], pair, field, worker=self.worker, timings_s=timings, **diag)
        if not send_or_stop(self.push, parts, self.stop, timeout_s=self.cfg.send_timeout()):
            if not self.stop:
                log.error("%s: the aggregator took no result for %.0f s: exiting", self.worker,
                          self.cfg.send_timeout())
            return False
        self.counts["pairs_done"] += field is not None
        self.dealer.send_multipart(doc_parts(Ready(run_id=self.run_id[0], worker=self.worker, credit=1,
                                                   done_seq=pair.seq)))
        return True

    def close(self) -> None:
        """Stop the heartbeats, deliver the last results (briefly when stopped), close the sockets."""
        self.done.set()
        if self.hb.is_alive():
            self.hb.join(timeout=2)
        self.push.close(linger=2000 if self.graceful else 500)
        self.dealer.close(0)
        self.ctx.term()
        how = "run stop" if self.graceful else (self.stop.reason or "source gone")
        log.info("%s stopped (%s): %s", self.worker, how, dict(self.counts))
