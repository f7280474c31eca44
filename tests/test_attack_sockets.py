"""Each class of hostile message, sent over real tcp sockets to each port of a running pipeline.

The run must go on to completion with every frame recorded, and every message
must be counted, not crash a stage (before: a nested header or a 2^70 shape
killed the aggregator or the source at about frame 14 of 120).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import zmq

from gelstream.stream.sinks.readback import read_h5
from gelstream.tests.stream_helpers import stage_endpoints, stop, wait_for, write_scene


def _attacks() -> list[list[bytes]]:
    base = {"kind": "frame", "schema_version": 1, "run_id": "x", "seq": 1, "index": 1, "time_s": 0.0,
            "wall_time": 0.0, "buffers": [{"name": "image", "dtype": "uint16", "shape": [4, 4]}]}

    def frame(**changes) -> bytes:
        return json.dumps({**base, **changes}).encode()

    deep = b"{\"a\":" * 100_000 + b"1" + b"}" * 100_000
    return [
        [b"frame", deep, b""],
        [b"ready", b"[" * 100_000 + b"]" * 100_000],
        [b"frame", frame(buffers=[{"name": "image", "dtype": "uint16", "shape": [2 ** 70, 1]}]), b""],
        [b"frame", frame(buffers=[{"name": "image", "dtype": "uint16", "shape": [2 ** 32, 2 ** 32]}]), b""],
        [b"frame", frame().replace(b'"seq": 1', b'"seq": ' + b"7" * 5000), b"\0" * 32],
        [b"received", json.dumps({"kind": "received", "schema_version": 1, "run_id": "x",
                                  "seqs": [10 ** 30]}).encode()],
        [b"ready", json.dumps({"kind": "ready", "schema_version": 1, "run_id": "x", "worker": "w",
                               "credit": 1e308}).encode()],
    ]


def _insecure(scene: Path) -> Path:
    """Plain tcp, so that the hostile bytes reach the decoders (with CURVE they never pass the handshake)."""
    scene.write_text(scene.read_text().replace("[stream]\n", "[stream]\ninsecure = true\n"))
    return scene



def test_hostile_messages_on_every_port_are_counted_and_the_run_completes(tmp_path):
    scene = _insecure(write_scene(tmp_path, n_frames=24, pacing="realtime", interval_s=0.15, transport="tcp",
                                  rerun=False, peer_timeout_s=5.0))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
    ctx = zmq.Context()
    socks = []
    try:
        log = out / "run.log"
        wait_for(lambda: log.exists() and "started aggregator pid" in log.read_text() and "listening"
                 in log.read_text(), timeout_s=60, what="the aggregator to bind")
        eps = stage_endpoints(log)
        wait_for(lambda: "first worker" in log.read_text(), timeout_s=60, what="a worker to start")
        push = ctx.socket(zmq.PUSH)  # to the aggregator's collect socket
        dealer = ctx.socket(zmq.DEALER)  # to the source's work socket, as a rogue worker would
        for s, ep in ((push, eps["collect"]), (dealer, eps["work"])):
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.SNDTIMEO, 2000)
            s.connect(ep)
            socks.append(s)
        time.sleep(0.3)
        for parts in _attacks():
            push.send_multipart(parts)
            dealer.send_multipart(parts)
        output, _ = proc.communicate(timeout=120)
    finally:
        for s in socks:
            s.close(0)
        ctx.term()
        stop(proc)
    assert proc.returncode == 0, output
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    assert doc["reason"] == "completed" and doc["gaps"] == []
    assert h5["frames"]["n_images"] == 24
    counts = doc["counts"]
    n = len(_attacks())
    # run_stop carries the source's counters as they are and the aggregator's with its prefix
    assert counts.get("bad_messages") == n and counts.get("aggregator_bad_messages") == n, counts
    assert counts.get("aggregator_bad_json_depth") == 2 and counts.get("bad_json_depth") == 2, counts
    text = log.read_text()
    assert "Traceback" not in text and "internal error" not in text


def test_a_subscription_flood_on_the_viewers_socket_does_not_stall_the_run(tmp_path):
    """Before: a 25 s flood of (un)subscriptions froze the run at 14/120 with no run_stop written."""
    import threading

    scene = _insecure(write_scene(tmp_path, n_frames=24, pacing="realtime", interval_s=0.15, transport="tcp",
                                  rerun=False, peer_timeout_s=3.0))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
    ctx = zmq.Context()
    done = threading.Event()
    sent = [0]

    def flood(endpoint: str) -> None:
        xsub = ctx.socket(zmq.XSUB)
        xsub.setsockopt(zmq.LINGER, 0)
        xsub.setsockopt(zmq.SNDHWM, 100_000)
        xsub.connect(endpoint)
        t_end = time.monotonic() + 8.0
        try:
            while not done.is_set() and time.monotonic() < t_end and sent[0] < 2_000_000:
                for i in range(500):
                    topic = b"t%d" % (sent[0] + i)
                    try:
                        xsub.send(b"\x01" + topic, zmq.NOBLOCK)
                        xsub.send(b"\x00" + topic, zmq.NOBLOCK)
                    except zmq.Again:
                        time.sleep(0.001)
                sent[0] += 500
        finally:
            xsub.close(0)

    thread = None
    try:
        log = out / "run.log"
        wait_for(lambda: log.exists() and "listening" in log.read_text(), timeout_s=60, what="the aggregator")
        thread = threading.Thread(target=flood, args=(stage_endpoints(log)["events"],), daemon=True)
        t0 = time.monotonic()
        thread.start()
        output, _ = proc.communicate(timeout=120)
        took = time.monotonic() - t0
    finally:
        done.set()
        if thread is not None:
            thread.join(timeout=10)
        ctx.term()
        stop(proc)
    assert sent[0] > 10_000
    assert proc.returncode == 0, output
    doc = read_h5(out / "run.h5")["attrs"]["run_stop"]
    assert doc["reason"] == "completed" and doc["gaps"] == [] and doc["counts"]["frames_recorded"] == 24
    assert took < 60, f"the run took {took:.1f} s under the flood"
