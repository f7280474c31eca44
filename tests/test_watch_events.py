"""tools/watch_events.py: a subscriber in its own process prints the events as the aggregator publishes them."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import zmq

from gelstream.analysis.events import Event
from gelstream.stream import messages as m
from gelstream.stream.aggregator import Aggregator
from gelstream.stream.scene import scene_from_dict
from gelstream.stream.sockets import free_tcp_port
from gelstream.tools.watch_events import endpoint_of_run

SHAPE = (32, 40)


def _messages(signal: list[float]) -> list[list]:
    rng = np.random.default_rng(0)
    grid = (3, 4)
    x, y = np.arange(4, dtype=np.float32) * 8 + 8, np.arange(3, dtype=np.float32) * 8 + 8
    out = []
    for i, s in enumerate(signal):
        img = rng.integers(100, 4000, SHAPE, dtype=np.uint16)
        common = {"run_id": "R", "seq": i, "index": i, "time_s": 20.0 * i, "wall_time": time.time(),
                  "uncaging_signal": s}
        # wire v2: every frame from the source, then (after the first) the worker's field alone
        out.append(m.encode(m.FrameHeader(**common, buffers=m.buffer_specs([("image", img)])), [img]))
        if i > 0:
            named = [("x", x), ("y", y), ("u", np.zeros(grid, np.float32)),
                     ("v", np.zeros(grid, np.float32)), ("valid", np.ones(grid, bool)),
                     ("quality", np.ones(grid, np.float32))]
            common.pop("uncaging_signal")
            out.append(m.encode(m.ResultHeader(**common, worker="t", buffers=m.buffer_specs(named)),
                                [a for _, a in named]))
    return out


def test_watcher_prints_each_event_as_it_is_published_and_ends_at_run_stop(tmp_path):
    endpoint = f"tcp://127.0.0.1:{free_tcp_port()}"
    ctx = zmq.Context()
    pub = ctx.socket(zmq.XPUB)
    pub.setsockopt(zmq.LINGER, 500)
    pub.bind(endpoint)
    (tmp_path / "endpoints.json").write_text(json.dumps({"events": endpoint}))
    assert endpoint_of_run(tmp_path, wait_s=1.0) == endpoint
    watcher = subprocess.Popen(
        [sys.executable, "-m", "gelstream.tools.watch_events", "--out", str(tmp_path), "--json", "--timeout-s", "30"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        subscribed: set[bytes] = set()
        deadline = time.monotonic() + 30
        while len(subscribed) < 3 and time.monotonic() < deadline:  # run_start, event, run_stop
            if pub.poll(100):
                frame = pub.recv()
                if frame[:1] == b"\x01":
                    subscribed.add(frame[1:])
        assert subscribed == {b"run_start", b"event", b"run_stop"}
        scene = scene_from_dict({"source": {"kind": "synthetic", "channels": 2, "n_frames": 10}, "interval_s": 20.0,
                                 "outputs": {"rerun": False}})
        agg = Aggregator(out_dir=tmp_path / "out", overwrite=False)
        agg.pub = pub
        agg.accept(m.decode(m.encode(m.RunStart(
            run_id="R", scene=scene.model_dump(mode="json"), versions={}, wall_time=0.0, shape=list(SHAPE),
            dtype="uint16", interval_s=20.0, n_frames=10, has_truth=False))))
        agg.welcome()
        pub.send_multipart([b"event", b"{not json"])  # a bad message: counted and skipped by the watcher
        signal = [700.0 - i for i in range(4)] + [950.0 - i for i in range(6)]
        for parts in _messages(signal):
            agg.accept(m.decode(parts))
            agg.release()
        agg.finish("completed")
        out, err = watcher.communicate(timeout=30)
    finally:
        if watcher.poll() is None:
            watcher.kill()
            watcher.wait(timeout=10)
        pub.close()
        ctx.term()
    assert watcher.returncode == 0, err
    docs = [json.loads(line) for line in out.splitlines()]
    assert [d["event"] for d in docs] == ["uncaging"]
    assert docs[0]["frame"] == 4 and docs[0]["time_s"] == 0.0 and docs[0]["confidence"] >= 0.5
    if "emitted_frame" in Event.__dataclass_fields__:
        assert docs[0]["emitted_frame"] == 5
    assert "1 undecodable message(s) skipped" in err


def test_watcher_without_a_run_is_one_line_and_times_out(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "gelstream.tools.watch_events"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "give the events endpoint or --out DIR" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "gelstream.tools.watch_events", f"tcp://127.0.0.1:{free_tcp_port()}",
                           "--timeout-s", "0.5"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 3 and "no message for 0.5 s" in proc.stderr
