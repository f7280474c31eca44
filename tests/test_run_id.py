"""Every control and result message is checked against the run_id (ipc has no CURVE), over real sockets.

A stray peer of another run (a stage left over from an earlier run, a worker pointed at the wrong run
folder) that reaches a run's ipc sockets is heard by nobody: its ``received``, ``ready`` and heartbeats at
the source, its ``run_stop``, results and heartbeats at the aggregator, its pairs and ``run_stop`` at a
worker are counted (``bad_run_id``) and dropped, and the run goes on unchanged.
"""

from __future__ import annotations

import time

import numpy as np
import zmq

from gelstream.stream import messages as m
from gelstream.stream.sinks.readback import read_h5
from gelstream.tests.stream_helpers import HandMadeSource, Stages, pairs_in, wait_for, write_scene

OTHER = "20261216T000000Z-0ther000"


def test_messages_of_another_run_reach_no_stage_over_ipc(tmp_path):
    """A rogue of another run confirms every seq, offers credit and sends a run_stop: the run is whole."""
    scene = write_scene(tmp_path, n_frames=60, pacing="realtime", interval_s=0.05, rerun=False, peer_timeout_s=2.0)
    st = Stages(tmp_path, scene, ["w1"])
    eps, out, log = st.endpoints, st.out, st.log
    ctx = zmq.Context()
    rogue = ctx.socket(zmq.DEALER)
    push = ctx.socket(zmq.PUSH)
    for s in (rogue, push):
        s.setsockopt(zmq.LINGER, 0)
    rogue.setsockopt(zmq.IDENTITY, b"rogue")
    got: list[str] = []
    try:
        wait_for(lambda: pairs_in(out) >= 3, timeout_s=60, what="3 pairs analysed")
        rogue.connect(eps.work)
        push.connect(eps.collect)
        now = time.time()
        # at the source: "every pair is in" (it would never send or re-send them), credit, a worker's heartbeat
        rogue.send_multipart(m.encode(m.Received(run_id=OTHER, seqs=list(range(1, 60)))))
        rogue.send_multipart(m.encode(m.Ready(run_id=OTHER, worker="rogue", credit=5, done_seq=2)))
        rogue.send_multipart(m.encode(m.Heartbeat(run_id=OTHER, sender="w1", wall_time=now)))
        # at the aggregator: an early end that looks complete, and a source's heartbeat
        push.send_multipart(m.encode(m.RunStop(run_id=OTHER, reason="completed", wall_time=now, expected_seqs=5)))
        push.send_multipart(m.encode(m.Heartbeat(run_id=OTHER, sender="source", wall_time=now)))
        st.wait_end()
        while rogue.poll(0):
            got.append(m.decode(rogue.recv_multipart()).kind)
    finally:
        rogue.close(0)
        push.close(0)
        ctx.term()
        st.stop_all()
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    c = doc["counts"]
    assert doc["reason"] == "completed" and doc["gaps"] == []
    assert c["frames_recorded"] == 60 and c["results"] == 59 and c.get("frames_alone", 0) == 0
    np.testing.assert_array_equal(h5["frames"]["index"], np.arange(1, 60))
    assert doc["stage_counts"]["source"]["bad_run_id"] == 3
    assert doc["stage_counts"]["aggregator"]["bad_run_id"] == 2
    assert "pair" not in got and "run_start" not in got, got  # the rogue was never dealt work
    text = log.read_text()
    assert text.count("(bad_run_id)") == 5 and "Traceback" not in text


def test_a_worker_takes_only_its_own_runs_pairs_and_run_stop(tmp_path):
    """A real worker behind a hand-made source: another run's run_stop does not end it, its pair is not done."""
    src = HandMadeSource(tmp_path, write_scene(tmp_path, peer_timeout_s=5.0), "w7")
    rng = np.random.default_rng(1)
    a = rng.random((64, 80)).astype(np.float32)
    b = np.roll(a, 1, axis=1)
    try:
        ident, _ = src.ready()
        start = src.run_start("R")
        src.send(ident, m.encode(start))
        src.send(ident, m.encode(m.RunStop(run_id=OTHER, reason="completed", wall_time=0.0)))
        src.send(ident, src.pair(OTHER, 1, b, a))
        src.send(ident, m.encode(m.RunStart(**{**start.model_dump(), "run_id": OTHER})))
        src.send(ident, src.pair("R", 2, b, a))
        results = [r.header for r in src.results(1, more_s=0.5)]
        alive = src.worker.poll() is None
        src.send(ident, m.encode(m.RunStop(run_id="R", reason="completed", wall_time=0.0)))
        src.worker.wait(timeout=10)
    finally:
        src.close()
    assert alive, "another run's run_stop ended the worker"
    assert [(r.kind, r.run_id, r.seq) for r in results] == [("result", "R", 2)] and not results[0].error
    assert src.worker.returncode == 0
    text = src.log.read_text()
    assert text.count("(bad_run_id)") == 3 and "'bad_run_id': 3" in text and "Traceback" not in text
