"""Bad input at the stream: each stage process logs one line, counts it, and keeps running."""

from __future__ import annotations

import json
import socket as pysocket
import time

import numpy as np
import zmq

from gelstream.stream import messages as m
from gelstream.stream.scene import load_scene
from gelstream.stream.sinks.readback import read_h5
from gelstream.stream.sockets import default_endpoints
from gelstream.tests.stream_helpers import HandMadeSource, gelstream, stop, wait_for, write_scene

SHAPE = (32, 40)


def _frame(run_id: str, seq: int, image: np.ndarray, *, reason: str = "") -> list:
    h = m.FrameHeader(run_id=run_id, seq=seq, index=seq, time_s=float(seq), wall_time=time.time(), reason=reason,
                      buffers=m.buffer_specs([("image", image)]))
    return m.encode(h, [image])


def _result(run_id: str, seq: int, image: np.ndarray, *, grid=(3, 4), u_shape=None, **flags) -> list:
    """A worker's result (wire v2: the field only; the frame itself comes from the source, see `_frame`)."""
    ny, nx = grid
    x, y = np.arange(nx, dtype=np.float32) * 8 + 8, np.arange(ny, dtype=np.float32) * 8 + 8
    u = np.zeros(u_shape or grid, np.float32)
    named = [("x", x), ("y", y), ("u", u), ("v", np.zeros(grid, np.float32)),
             ("valid", np.ones(grid, bool)), ("quality", np.ones(grid, np.float32))]
    h = m.ResultHeader(run_id=run_id, seq=seq, index=seq, time_s=float(seq), wall_time=time.time(), worker="t",
                       buffers=m.buffer_specs(named), **flags)
    return m.encode(h, [a for _, a in named])


def test_aggregator_survives_and_counts_every_kind_of_bad_message(tmp_path):
    scene_path = write_scene(tmp_path, rerun=False, peer_timeout_s=5.0)
    scene = load_scene(scene_path)
    eps = default_endpoints(transport="tcp")
    out = tmp_path / "out"
    log = tmp_path / "agg.log"
    agg = gelstream("aggregator", "--scene", str(scene_path), "--endpoints", eps.as_arg(), "--out", str(out),
                    log=log)
    wait_for(lambda: "listening" in log.read_text(), timeout_s=30, what="the aggregator to bind")
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 0)
    push.connect(eps.resolve("collect", timeout_s=30))  # the port the aggregator bound (port 0)
    rng = np.random.default_rng(5)
    img = rng.integers(100, 4000, SHAPE, dtype=np.uint16)
    try:
        start = m.RunStart(run_id="R", scene=scene.model_dump(mode="json"), versions={"x": "1"}, wall_time=0.0,
                           shape=list(SHAPE), dtype="uint16", interval_s=1.0, n_frames=4, has_truth=False)
        push.send_multipart(m.encode(start))
        wait_for(lambda: "run R:" in log.read_text(), timeout_s=30, what="the run to open")  # PUSH connected
        good0 = _frame("R", 0, img)
        bad = [
            [bytes(rng.integers(0, 256, 64, dtype=np.uint8))],  # random bytes, one part
            [bytes(rng.integers(128, 256, 16, dtype=np.uint8)), b"x", b"y"],  # random bytes, three parts
            [b"frame", b"{not json"],  # malformed header
            [b"frame", json.dumps({**json.loads(bytes(good0[1])), "schema_version": 7}).encode(), img],
            [good0[0], good0[1], img.tobytes()[:-2]],  # header shape disagrees with the buffer
            _frame("R", 1, np.zeros((16, 16), np.uint16)),  # frame of another shape
            _result("R", 1, img, u_shape=(2, 4)),  # field arrays disagree with the grid
            _frame("OTHER", 1, img),  # another run
        ]
        for parts in bad:
            push.send_multipart(parts, copy=False)
        port = int(eps.resolve("collect").rsplit(":", 1)[1])
        with pysocket.create_connection(("127.0.0.1", port), timeout=2) as raw:
            raw.sendall(b"\x00\x01garbage" * 50)
            time.sleep(0.3)
        time.sleep(0.3)
        nan_img = img.copy()
        for parts in (good0, _frame("R", 1, img), _result("R", 1, img, nonfinite_px=5), _frame("R", 2, nan_img),
                      _result("R", 2, nan_img, blank=True), _frame("R", 3, img, reason="worker_lost")):
            push.send_multipart(parts, copy=False)
        # a late viewer is welcomed with the run_start and the latest update, with nothing new produced
        time.sleep(1.0)  # the aggregator has published updates 1 and 2 to nobody
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(eps.resolve("events"))
        welcome = []
        t_end = time.monotonic() + 10
        while time.monotonic() < t_end and not (len(welcome) >= 2 and welcome[-2].kind == "run_start"):
            if sub.poll(200):
                welcome.append(m.decode(sub.recv_multipart()).header)
        sub.close(0)
        assert [w.kind for w in welcome[-2:]] == ["run_start", "update"], welcome
        assert welcome[-2].run_id == "R" and welcome[-1].index == 2
        push.send_multipart(m.encode(m.RunStop(run_id="R", reason="completed", wall_time=0.0, expected_seqs=4,
                                               counts={"frames_sent": 4})))
        agg.wait(timeout=30)
    finally:
        push.close(0)
        ctx.term()
        stop(agg)
    assert agg.returncode == 0
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    c = doc["counts"]
    expected = {"bad_parts": 1, "bad_topic": 1, "bad_json": 1, "bad_schema_version": 1, "bad_buffer_size": 1,
                "bad_frame_shape": 1, "bad_result_buffers": 1, "bad_run_id": 1, "bad_handshakes": 1}
    assert {k: c.get(k, 0) for k in expected} == expected
    assert c["bad_messages"] == sum(expected.values())
    assert c["nonfinite_pairs"] == 1 and c["blank_pairs"] == 1
    assert c["frames_recorded"] == 4 and c["results"] == 2 and c["frames_alone"] == 1
    # frame 3 came alone (no worker analysed its pair): the run is not 'completed' although the source says so
    # (issue 14 item 2; before: 'completed')
    assert doc["reason"] == "worker_lost" and doc["gaps"] == []
    assert h5["frames"]["n_images"] == 4
    np.testing.assert_array_equal(h5["frames"]["index"], [1, 2])
    text = log.read_text()
    for key in expected:
        if key != "bad_handshakes":
            assert len([ln for ln in text.splitlines() if f"({key})" in ln]) == 1, key
    assert "Traceback" not in text


def test_worker_survives_bad_messages_and_counts_nan_and_blank_frames(tmp_path):
    src = HandMadeSource(tmp_path, write_scene(tmp_path, peer_timeout_s=5.0), "w9", worker_scene=True)
    try:
        ident, ready = src.ready()
        assert ready.worker == "w9" and ready.credit == 2
        rng = np.random.default_rng(0)
        a = rng.random((64, 80)).astype(np.float32)
        b = np.roll(a, 1, axis=1)
        b[5, 7] = np.nan
        src.send(ident, [b"junk"])
        src.send(ident, [b"pair", b'{"schema_version": 1, "kind": "pair"'])
        src.send(ident, m.encode(src.run_start("R")))  # the source sends the run's settings first
        for seq, (prev, cur) in enumerate([(a, b), (np.zeros_like(a), a), (a[:32, :40].copy(), a)], start=1):
            src.send(ident, src.pair("R", seq, cur, prev))
        results = src.results(3)
        acks = [src.ready()[1] for _ in range(3)]
        src.send(ident, m.encode(m.RunStop(run_id="R", reason="completed", wall_time=0.0)))
        src.worker.wait(timeout=10)
    finally:
        src.close()
    assert src.worker.returncode == 0
    r1, r2, r3 = (r.header for r in results)
    assert (r1.seq, r1.nonfinite_px, r1.blank) == (1, 1, False)
    assert (r2.seq, r2.nonfinite_px, r2.blank) == (2, 0, True)
    assert not results[1].arrays["valid"].any() or np.isfinite(results[0].arrays["u"]).any()
    # a pair PIV cannot take (frames of two shapes): reported without a field, acknowledged (wire v2: the
    # frame itself went to the aggregator from the source, nothing travels back)
    assert (r3.kind, r3.seq, r3.error.split(":")[0]) == ("result", 3, "piv_error") and not results[2].arrays
    assert sorted(ack.done_seq for ack in acks) == [1, 2, 3] and all(ack.credit == 1 for ack in acks)
    text = src.log.read_text()
    assert text.count("bad message on w9 work socket dropped") == 2
    assert text.count("PIV of pair seq=3 (frame 3) failed") == 1
    assert "Traceback" not in text


class ListSource:
    """A real `FrameSource` over a list of frames (some of them bad)."""

    def __init__(self, images: list[np.ndarray], *, interval_s: float = 1.0) -> None:
        self.images = images
        self.shape = images[0].shape
        self.dtype = images[0].dtype
        self.interval_s = interval_s
        self.n_frames = len(images)
        self.truth_meta: dict = {}
        self.closed = False

    def __iter__(self):
        from gelstream.stream.frame import Frame

        for i, img in enumerate(self.images):
            yield Frame(index=i, time_s=i * self.interval_s, image=img, wall_time=time.time())

    def close(self) -> None:
        self.closed = True


def test_source_skips_and_counts_frames_of_another_shape_or_dtype(tmp_path):
    """The source stage (in this process) with real worker and aggregator processes."""
    from gelstream.stream.source_proc import run_source

    scene_path = write_scene(tmp_path, rerun=False, peer_timeout_s=3.0)
    scene = load_scene(scene_path)
    eps = default_endpoints(transport="ipc", run_dir=tmp_path / "s")
    out = tmp_path / "out"
    log = tmp_path / "stages.log"
    rng = np.random.default_rng(8)
    good = [rng.integers(100, 4000, (96, 128), dtype=np.uint16) for _ in range(5)]
    images = [good[0], good[1], np.zeros((16, 16), np.uint16), good[2], good[3].astype(np.float32), good[4]]
    source = ListSource(images)
    agg = gelstream("aggregator", "--endpoints", eps.as_arg(), "--out", str(out), log=log)
    wrk = gelstream("worker", "--scene", str(scene_path), "--endpoints", eps.as_arg(), log=log)
    try:
        doc = run_source(scene, eps, run_id="S1", source=source, worker_wait_s=30)
        agg.wait(timeout=30)
        wrk.wait(timeout=10)
    finally:
        stop(agg, wrk)
    assert source.closed
    assert doc["reason"] == "completed" and doc["counts"]["bad_frame_shape"] == 2
    h5 = read_h5(out / "run.h5")
    assert h5["frames"]["n_images"] == 4
    np.testing.assert_array_equal(h5["frames"]["index"], [1, 3, 5])  # source indices; the bad ones skipped
    assert h5["attrs"]["run_stop"]["gaps"] == []


def test_a_missing_seq_is_skipped_after_a_while_and_reported_as_a_gap(tmp_path):
    """Seq 1 never comes: the aggregator does not stall; it goes on after 2 peer timeouts and reports the gap."""
    scene_path = write_scene(tmp_path, rerun=False, peer_timeout_s=0.5)
    scene = load_scene(scene_path)
    eps = default_endpoints(transport="ipc", run_dir=tmp_path / "s")
    out = tmp_path / "out"
    log = tmp_path / "agg.log"
    agg = gelstream("aggregator", "--scene", str(scene_path), "--endpoints", eps.as_arg(), "--out", str(out),
                    log=log)
    wait_for(lambda: "listening" in log.read_text(), timeout_s=30, what="the aggregator to bind")
    ctx = zmq.Context()
    push, sub = ctx.socket(zmq.PUSH), ctx.socket(zmq.SUB)
    for sock in (push, sub):
        sock.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"update")
    push.connect(eps.resolve("collect", timeout_s=30))  # the port the aggregator bound (port 0)
    sub.connect(eps.events)
    img = np.random.default_rng(3).integers(100, 4000, SHAPE, dtype=np.uint16)
    try:
        start = m.RunStart(run_id="G", scene=scene.model_dump(mode="json"), versions={}, wall_time=0.0,
                           shape=list(SHAPE), dtype="uint16", interval_s=1.0, n_frames=4, has_truth=False)
        push.send_multipart(m.encode(start))
        t0 = time.monotonic()
        for parts in (_frame("G", 0, img), _frame("G", 2, img), _result("G", 2, img), _frame("G", 3, img),
                      _result("G", 3, img)):
            push.send_multipart(parts, copy=False)
        hb = m.encode(m.Heartbeat(run_id="G", sender="source", wall_time=0.0))
        got = None
        while got is None and time.monotonic() - t0 < 10:
            push.send_multipart(hb)  # the source is alive, just seq 1 is lost
            if sub.poll(100):
                got = m.decode(sub.recv_multipart()).header
        waited = time.monotonic() - t0
        push.send_multipart(m.encode(m.RunStop(run_id="G", reason="completed", wall_time=0.0, expected_seqs=4)))
        agg.wait(timeout=20)
    finally:
        push.close(0)
        sub.close(0)
        ctx.term()
        stop(agg)
    assert got is not None and got.index == 2
    assert 1.5 < waited < 6  # skip_after_s = 2 x 0.5 s + 1 s
    h5 = read_h5(out / "run.h5")
    assert h5["attrs"]["run_stop"]["gaps"] == [[1, 1]]
    np.testing.assert_array_equal(h5["frames"]["index"], [2, 3])
    assert "seq 1..1 missing: skipped" in log.read_text()
