"""The rerun sink behind a bounded queue (`BackgroundSink`): a slow sink never slows the analysis.

The sink is the real `RerunSink`, slowed by its ``delay_s`` (a sleep before each image set), and the
recording is read back with rerun's own reader.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from gelstream.analysis.events import Event
from gelstream.stream.sinks.background import BackgroundSink
from gelstream.stream.sinks.rerun_sink import RerunSink, read_rrd
from gelstream.tests.sink_helpers import make_frame, make_result, make_scene

N_PAIRS = 30
DELAY_S = 0.1
PACE_S = 0.01
"""The analysis produces a pair every 10 ms; the slowed sink needs 2 x 100 ms per pair."""


def _feed(sink, n_pairs: int, pace_s: float) -> list[float]:
    """Frames and results at the analysis' pace; returns how long each pair's calls took."""
    took = []
    sink.write_frame(make_frame(0))
    for i in range(1, n_pairs + 1):
        t0 = time.perf_counter()
        sink.write_frame(make_frame(i))
        sink.write_result(make_result(i))
        if i == 5:
            sink.write_event(Event("detachment", 5, 6.0, 0.8, "left wall"))
        took.append(time.perf_counter() - t0)
        time.sleep(pace_s)
    return took


def test_a_slowed_rerun_sink_keeps_the_analysis_pace_and_every_metric(tmp_path):
    inner = RerunSink(tmp_path / "run.rrd", make_scene(hdf5=False), run_id="slow", overwrite=False, delay_s=DELAY_S)
    sink = BackgroundSink(inner, max_images=4)
    t0 = time.perf_counter()
    took = _feed(sink, N_PAIRS, PACE_S)
    fed_s = time.perf_counter() - t0
    counts = sink.run_stop_counts(drain_s=0.5)
    sink.close({"reason": "completed"})
    # inline, the sink would need >= 2 * N_PAIRS * DELAY_S = 6 s; behind the queue the pairs keep their pace
    assert fed_s < 0.5 * 2 * N_PAIRS * DELAY_S, fed_s
    assert max(took) < DELAY_S, max(took)  # no call ever waited for an image to be logged
    rrd = read_rrd(tmp_path / "run.rrd")
    pairs = range(1, N_PAIRS + 1)
    # every result's metrics are in the recording, whatever was dropped
    assert rrd["scalars"]["/metrics/hencky_areal"] == pytest.approx({i: -0.001 * i for i in pairs})
    assert rrd["scalars"]["/metrics/q_abs"] == pytest.approx({i: 0.1 * i for i in pairs})
    assert any("detachment at frame 5" in t for t in rrd["text"]["/events"])
    assert any("run stopped: completed" in t for t in rrd["text"]["/events"])
    # images were dropped, and every dropped one is counted
    frames_logged = rrd["rows"].get("/camera/image", 0)
    pairs_logged = rrd["rows"].get("/camera/image/piv", 0)
    assert counts["rerun_frames_dropped"] > 0 and counts["rerun_pair_images_dropped"] > 0
    assert frames_logged + counts["rerun_frames_dropped"] == N_PAIRS + 1
    assert pairs_logged + counts["rerun_pair_images_dropped"] == N_PAIRS
    assert counts["rerun_queue_peak"] <= 4
    assert "rerun_sink_errors" not in counts


def test_a_fast_sink_drops_nothing_and_keeps_the_order(tmp_path):
    inner = RerunSink(tmp_path / "run.rrd", make_scene(hdf5=False), run_id="fast", overwrite=False)
    sink = BackgroundSink(inner)
    _feed(sink, 8, 0.0)
    sink.set_time_origin(1.0)  # queued after every record: shifts them all
    counts = sink.run_stop_counts()
    sink.close({"reason": "completed"})
    sink.close({"reason": "completed"})  # idempotent
    assert not any(k.endswith("_dropped") for k in counts)
    rrd = read_rrd(tmp_path / "run.rrd")
    assert rrd["rows"]["/camera/image"] == 9 and rrd["rows"]["/camera/image/piv"] == 8
    # make_result's time_s is 2 i - 4; the origin moved 1 s later
    times = rrd["time_since_uncaging_s"]["/metrics/hencky_areal"]
    assert times == pytest.approx({i: 2.0 * i - 5.0 for i in range(1, 9)})


def test_a_failing_record_is_counted_and_its_numbers_still_written(tmp_path):
    inner = RerunSink(tmp_path / "run.rrd", make_scene(hdf5=False), run_id="bad", overwrite=False)
    sink = BackgroundSink(inner)
    sink.write_frame(make_frame(0))
    bad = make_result(1, maps={"strain_xx": np.zeros((3, 4), np.float32)})
    object.__setattr__(bad, "field", None)  # the sink cannot draw arrows from this one
    sink.write_result(bad)
    sink.write_result(make_result(2))
    counts = sink.run_stop_counts()
    sink.close({"reason": "completed"})
    assert counts["rerun_sink_errors"] == 1
    rrd = read_rrd(tmp_path / "run.rrd")
    assert rrd["scalars"]["/metrics/q_abs"] == pytest.approx({1: 0.1, 2: 0.2})
    assert rrd["rows"]["/camera/image/piv"] == 1  # pair 2's arrows; pair 1 had none to draw


def test_bounds_are_checked(tmp_path):
    inner = RerunSink(tmp_path / "run.rrd", make_scene(hdf5=False), run_id="b", overwrite=False)
    try:
        with pytest.raises(ValueError, match="max_images=0"):
            BackgroundSink(inner, max_images=0)
    finally:
        inner.close({"reason": "completed"})


def test_a_slowed_rerun_sink_in_a_real_pipeline_keeps_the_pace_and_loses_no_result(tmp_path, monkeypatch):
    """The whole pipeline with the rerun sink slowed to 1 s per image set (inline: >= 31 s of sink work)."""
    from gelstream.stream.pipeline import Pipeline
    from gelstream.stream.scene import load_scene
    from gelstream.stream.sinks import RERUN_DELAY_ENV
    from gelstream.stream.sinks.readback import read_h5
    from gelstream.tests.stream_helpers import write_scene

    n = 16
    monkeypatch.setenv(RERUN_DELAY_ENV, "1.0")  # the aggregator stage inherits it
    scene = load_scene(write_scene(tmp_path, n_frames=n, height=64, width=96))
    out = tmp_path / "out"
    summary = Pipeline(scene, out).run(handle_signals=False)
    doc = summary["run_stop"]
    assert doc["reason"] == "completed" and doc["gaps"] == []
    # the metrics kept the analysis' pace: handing a pair to the sinks took a small fraction of one slowed
    # image set (inline it would take >= 1 s each)
    assert summary["timings"]["sinks_median_s"] < 0.1, summary["timings"]
    h5 = read_h5(out / "run.h5")
    assert h5["frames"]["n_images"] == n  # the archive lost nothing
    rrd = read_rrd(out / "run.rrd")
    got = rrd["scalars"]["/metrics/hencky_areal"]
    assert sorted(got) == list(range(1, n))  # every result in the recording
    np.testing.assert_allclose([got[i] for i in range(1, n)], h5["metrics"]["hencky_areal"], rtol=1e-5,
                               equal_nan=True)  # fmt: skip
    counts = doc["counts"]
    dropped = counts.get("rerun_frames_dropped", 0) + counts.get("rerun_pair_images_dropped", 0)
    assert dropped > 0  # 2 x 15 + 1 image sets cannot be logged in the run's few seconds plus the drain
    assert rrd["rows"].get("/camera/image", 0) + counts.get("rerun_frames_dropped", 0) == n
    assert h5["attrs"]["run_stop"]["counts"]["rerun_frames_dropped"] == counts.get("rerun_frames_dropped", 0)


def test_the_supervisor_waits_for_the_drain_and_for_big_files_to_close(tmp_path):
    from gelstream.stream import pipeline
    from gelstream.stream.sinks import background

    assert pipeline.RERUN_DRAIN_S == background.DRAIN_S
    scene = make_scene()
    p = pipeline.Pipeline(scene, tmp_path)
    base = p.close_wait_s()
    assert base == pytest.approx(pipeline.SHUTDOWN_S + background.DRAIN_S)
    with open(tmp_path / "run.h5", "wb") as f:  # a sparse 2 GiB run.h5: the aggregator gets 2 minutes more
        f.truncate(2 * 2**30)
    assert p.close_wait_s() == pytest.approx(base + 2 * pipeline.CLOSE_S_PER_GIB)


def test_a_deferred_sink_opens_in_its_thread_and_loses_nothing_queued_before(tmp_path):
    import threading

    path = tmp_path / "run.rrd"
    built = []
    go = threading.Event()

    def make():
        built.append(threading.current_thread().name)
        go.wait(30)  # a slow opening (rerun's import): the analysis goes on meanwhile
        return RerunSink(path, make_scene(hdf5=False), run_id="late", overwrite=False)

    sink = BackgroundSink.deferred(make, path, max_images=2, open_after_s=30.0)
    assert sink.path == path and not hasattr(sink, "live")  # nothing of the wrapped sink before it is open
    sink.write_frame(make_frame(0))
    time.sleep(0.2)
    assert not built  # not opened before it is needed
    t0 = time.perf_counter()
    for i in range(1, 6):  # more images than max_images wait for the opening: none is dropped for it
        sink.write_frame(make_frame(i))
        sink.write_result(make_result(i))
    assert time.perf_counter() - t0 < 1.0  # no call waited for the opening
    assert not sink.opened.is_set()
    go.set()
    counts = sink.run_stop_counts()
    sink.close({"reason": "completed"})
    assert built == ["rerun-sink"]
    assert not any(k.endswith("_dropped") for k in counts), counts
    rrd = read_rrd(path)
    assert rrd["rows"]["/camera/image"] == 6 and rrd["rows"]["/camera/image/piv"] == 5
    assert rrd["scalars"]["/metrics/q_abs"] == pytest.approx({i: 0.1 * i for i in range(1, 6)})


def test_a_deferred_sink_that_cannot_open_counts_what_it_lost(tmp_path):
    def make():
        raise OSError("disk gone")

    sink = BackgroundSink.deferred(make, tmp_path / "run.rrd", open_after_s=0.0)
    sink.write_frame(make_frame(0))
    sink.write_result(make_result(1))
    counts = sink.run_stop_counts()
    sink.close({"reason": "completed"})  # never hangs
    assert counts["rerun_open_failed"] == 1 and counts["rerun_sink_errors"] == 1
    assert sink.counts["rerun_lost_unopened"] >= 2
