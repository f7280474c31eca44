"""End to end over real processes and real ZeroMQ sockets: late worker, killed worker, SIGINT, demo."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gelstream.stream.pipeline import Pipeline
from gelstream.stream.scene import load_scene
from gelstream.stream.sinks.readback import read_h5, read_rrd
from gelstream.tests.stream_helpers import Stages, pairs_in, pid_alive, wait_for, write_scene


def test_late_joining_workers_lose_no_frame(tmp_path):
    """Two workers start 2 s after the source has frames ready: still every frame arrives, reordered by seq."""
    scene = load_scene(write_scene(tmp_path, n_frames=12))
    out = tmp_path / "out"
    summary = Pipeline(scene, out, worker_delay_s=2.0, n_workers=2).run(handle_signals=False)
    stop_doc = summary["run_stop"]
    assert stop_doc["reason"] == "completed"
    assert stop_doc["gaps"] == []
    assert stop_doc["counts"]["frames_sent"] == 12
    h5 = read_h5(out / "run.h5")
    assert h5["frames"]["n_images"] == 12  # every raw frame, the first included
    np.testing.assert_array_equal(h5["frames"]["index"], np.arange(1, 12))  # one entry per pair, keyed by later frame
    assert len(h5["metrics"]["hencky_areal"]) == 11
    assert h5["attrs"]["run_stop"]["reason"] == "completed"
    rrd = read_rrd(out / "run.rrd")
    assert sorted(rrd["scalars"]["/metrics/hencky_areal"]) == list(range(1, 12))
    np.testing.assert_allclose([rrd["scalars"]["/metrics/hencky_areal"][i] for i in range(1, 12)],
                               h5["metrics"]["hencky_areal"], rtol=1e-5, equal_nan=True)
    log = (out / "run.log").read_text()
    assert "first worker" in log
    done = [int(n) for n in re.findall(r"\[worker-\d\].*stopped.*'pairs_done': (\d+)", log)]
    assert len(done) == 2 and sum(done) == 11


def test_a_dead_workers_pairs_are_resent_to_the_other(tmp_path):
    """Kill one of two workers mid-run: its unacknowledged pairs go to the other; the run completes."""
    # as fast as consumed: each worker always holds its credit's worth of unacknowledged pairs
    # peer_timeout_s 2 s: at load 17 on 2 cores the live worker too went silent for 1 s and was declared lost
    path = write_scene(tmp_path, n_frames=240, pacing="max", rerun=False, peer_timeout_s=2.0)
    st = Stages(tmp_path, path, ["w1", "w2"])
    out = st.out
    try:
        # early, while the source still has most frames to send, so w1 holds unacknowledged pairs
        wait_for(lambda: pairs_in(out) >= 4, timeout_s=60, what="4 pairs analysed")
        # a worker at max pacing holds a pair only while it works on it (0 or 1 at a random instant): stopped
        # first, it keeps the pairs its credit brings (in its socket, unacknowledged) until it is killed
        os.kill(st.workers["w1"].pid, signal.SIGSTOP)
        time.sleep(0.5)
        st.kill("w1")
        st.wait_end(agg_s=40)
    finally:
        st.stop_all()
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    c = doc["counts"]
    assert doc["reason"] == "completed" and doc["gaps"] == []
    assert c["workers_lost"] == 1 and c["resent_pairs"] >= 1
    assert c["frames_sent"] == c["frames_recorded"] == h5["frames"]["n_images"] == 240
    assert c.get("frames_unanalysed", 0) == 0 and c.get("frames_alone", 0) == 0
    assert c["results"] == 239  # every pair analysed, the dead worker's by the other one
    np.testing.assert_array_equal(h5["frames"]["index"], np.arange(1, 240))


def test_killed_worker_ends_the_run_cleanly_with_every_frame_recorded(tmp_path):
    """SIGKILL the only worker mid-run: run-stop says worker_lost, every frame of the recording is in run.h5.

    The stages are started alone with explicit tcp endpoints, as for a worker on another host. Without a
    worker the source reads on to the end and records the remaining frames alone (issue 14 item 7).
    """
    path = write_scene(tmp_path, n_frames=400, pacing="realtime", interval_s=0.025, rerun=False, peer_timeout_s=1.0)
    st = Stages(tmp_path, path, ["w1"], transport="tcp")
    out, agg, src = st.out, st.agg, st.src
    try:
        wait_for(lambda: pairs_in(out) > 20, timeout_s=60, what="21 pairs analysed")  # of 10 s of frames
        st.kill("w1")
        st.wait_end(agg_s=40)  # the source reads the recording to its end (10 s of frames)
    finally:
        st.stop_all()
    assert agg.returncode == 0 and src.returncode == 0
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    assert doc["reason"] == "worker_lost"
    counts = doc["counts"]
    assert counts["workers_lost"] == 1
    # every frame is sent and recorded (before: the source stopped reading, 20 < frames_sent < 400); the
    # worker died mid-run, so the analysed part ends early
    assert counts["frames_sent"] == 400 and 20 < counts["results"] < 399
    assert counts["frames_unanalysed"] == counts["frames_alone"] == 399 - counts["results"]
    assert doc["gaps"] == []
    assert h5["frames"]["n_images"] == counts["frames_sent"] == counts["frames_recorded"]
    assert len(h5["frames"]["index"]) == counts["results"]
    assert counts["results"] + counts.get("frames_alone", 0) + 1 == counts["frames_sent"]


def test_sigint_stops_every_stage_within_5s_with_closed_files(tmp_path):
    """Ctrl-C on ``gelstream run``: all stages exit in < 5 s; run.h5 and run.rrd are valid and closed."""
    path = write_scene(tmp_path, n_frames=2000, pacing="realtime", interval_s=0.05)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(path), "--out", str(out),
                             "--no-progress", "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: (out / "run.log").exists() and "first worker" in (out / "run.log").read_text(),
                 timeout_s=40, what="a worker at work")
        time.sleep(1.5)
        pids = [int(p) for p in re.findall(r"started \S+ pid (\d+)", (out / "run.log").read_text())]
        assert len(pids) == 4
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=10)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert elapsed < 5.0, f"shutdown took {elapsed:.2f} s"
    assert not [p for p in pids if pid_alive(p)]
    assert proc.returncode == 130
    h5 = read_h5(out / "run.h5")
    assert h5["attrs"]["run_stop"]["reason"] == "interrupted"
    counts = h5["attrs"]["run_stop"]["counts"]
    assert h5["frames"]["n_images"] == counts["frames_recorded"] >= 3
    assert counts["frames_recorded"] == counts["frames_sent"]
    assert read_rrd(out / "run.rrd")["rows"]["/camera/image"] == counts["frames_recorded"]
    log = (out / "run.log").read_text()
    assert not re.search(r"(aggregator|source) pid \d+ did not stop in time", log)


def test_demo_end_to_end_follows_the_truth(tmp_path):
    """``gelstream demo``: 60 frames in run.h5 and run.rrd; the measured strain follows the synthetic truth."""
    out = tmp_path / "demo"
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "gelstream", "demo", "--out", str(out)], capture_output=True,
                          text=True, timeout=240)
    elapsed = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert elapsed < 120
    assert "frames recorded 60" in proc.stdout and str(out / "run.h5") in proc.stdout
    h5 = read_h5(out / "run.h5")
    assert h5["frames"]["n_images"] == 60
    measured = h5["metrics"]["hencky_areal"]
    truth = h5["truth"]["mean_areal_hencky"]
    assert measured.shape == truth.shape == (59,)
    # the truth contracts slowly while pinned and fast after detachment (frame 30): the measurement must follow
    assert np.corrcoef(measured, truth)[0, 1] > 0.9
    assert 0.6 < measured.sum() / truth.sum() < 1.4
    before, after = measured[h5["frames"]["index"] < 30], measured[h5["frames"]["index"] >= 30]
    assert after.mean() < 3 * before.mean() < 0  # contraction is negative strain; faster once detached
    # the accumulated (Lagrangian) areal strain and the boundary strain end within a few % of the truth.
    # Measured on this scene (uncaged at frame 5, blocks of 10 pairs): -0.1465 against -0.1505, 2.7 % under
    # (-0.1431, 4.9 %, before balanced's refinement passes, which converge the pairs after the detachment:
    # the predicted pair at the step 0.21 -> 0.07 px RMS, the cold block start after it 0.15 -> 0.07 px).
    true_cum = float(np.sum(truth))
    assert h5["metrics"]["hencky_areal_cum"][-1] == pytest.approx(true_cum, rel=0.05)
    assert h5["metrics"]["boundary_hencky_cum"][-1] == pytest.approx(true_cum, rel=0.1)
    # the detachment is flagged live at the true frame (30), once, and no rupture is reported
    kinds = [e["kind"] for e in h5["events"]]
    detach = [e for e in h5["events"] if e["kind"] == "detachment"]
    assert len(detach) == 1 and detach[0]["frame"] == h5["truth_attrs"]["detach_frame"] == 30
    assert 30 <= detach[0]["emitted_frame"] <= 32 and "wall=both" in detach[0]["detail"]
    assert not {"local_rupture", "global_rupture"} & set(kinds)
    summary = h5["attrs"]["run_stop"]["analysis_summary"]  # whole-run numbers at the end of the run
    # frames 0-4 precede uncaging (no motion): the stall ends when the pinned contraction starts, after frame 5
    assert 0 < summary["stall_time_s"] <= 3 * 2.0 and summary["stall_reason_code"] == 0
    assert summary["rise_time_s"] > 0 and summary["n_bad_frames"] == 0
    # the whole-run correlation matrix and its full-row kurtosis, one row per analysed pair, written at close
    off = h5["offline"]
    assert off["correlation_matrix"].shape == (59, 59) and len(off["kurtosis_offline"]) == 59
    np.testing.assert_array_equal(off["correlation_frames"], h5["frames"]["index"])
    assert off["correlation_mask"].any() and not off["correlation_mask"].all()  # the gel's windows only
    rrd = read_rrd(out / "run.rrd")
    assert rrd["rows"]["/camera/image"] == 60
    series = rrd["scalars"]["/metrics/hencky_areal"]
    np.testing.assert_allclose([series[i] for i in h5["frames"]["index"]], measured, rtol=1e-5)
    assert {"frame"} <= set(rrd["timelines"]["/metrics/hencky_areal"])
