"""Run results tell the truth: exact reasons, gaps are not 'success', every stage's bad input is added up."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

from gelstream.commands._summary import EXIT_EARLY, bad_input_by_stage, exit_status
from gelstream.stream.sinks.readback import read_h5
from gelstream.tests.stream_helpers import stop, wait_for, write_scene


def test_a_completed_run_with_gaps_does_not_exit_0():
    assert exit_status({"run_stop": {"reason": "completed", "gaps": []}}) == 0
    assert exit_status({"run_stop": {"reason": "completed", "gaps": [[22, 119]]}}) == EXIT_EARLY
    assert exit_status({"run_stop": {"reason": "source_lost", "gaps": []}}) == EXIT_EARLY
    assert exit_status({"run_stop": {"reason": "interrupted"}}) == 130


def test_bad_input_is_added_up_over_every_stage():
    counts = {"bad_json": 2, "bad_messages": 3, "bad_topic": 1, "aggregator_bad_json": 57,
              "aggregator_bad_messages": 57, "frames_sent": 10, "source_bad_frame_shape": 0}
    assert bad_input_by_stage(counts) == {"source": {"bad_json": 2, "bad_topic": 1}, "aggregator": {"bad_json": 57}}


def test_killing_the_source_ends_the_run_source_lost_with_valid_files(tmp_path):
    scene = write_scene(tmp_path, n_frames=60, pacing="realtime", interval_s=0.2, rerun=False, peer_timeout_s=2.0)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
    try:
        log = out / "run.log"
        wait_for(lambda: log.exists() and "first worker" in log.read_text(), timeout_s=60, what="the run to start")
        time.sleep(2.5)  # about 12 of the 60 frames (0.2 s apart) have gone through
        pid = int(re.search(r"started source pid (\d+)", log.read_text()).group(1))
        os.kill(pid, signal.SIGKILL)
        output, _ = proc.communicate(timeout=60)
    finally:
        stop(proc)
    assert proc.returncode == EXIT_EARLY, output
    assert "source_lost" in output
    h5 = read_h5(out / "run.h5")
    assert h5["attrs"]["run_stop"]["reason"] == "source_lost"
    assert 5 <= h5["frames"]["n_images"] < 60


def test_replaying_a_truncated_recording_records_every_readable_frame_and_says_so(tmp_path):
    """Before: a 120-frame ImageJ TIFF cut to about 60 readable frames replayed as 1 frame, 'completed', rc 0."""
    import numpy as np
    import tifffile

    data = np.random.default_rng(8).integers(200, 4000, (40, 48, 64), dtype=np.uint16)
    rec = tmp_path / "cut.tif"
    tifffile.imwrite(rec, data, imagej=True, metadata={"axes": "TYX", "finterval": 2.0})
    raw = rec.read_bytes()
    rec.write_bytes(raw[: len(raw) // 2])
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "gelstream", "replay", str(rec), "--out", str(out), "--max-speed"],
                          capture_output=True, text=True, timeout=180, stdin=subprocess.DEVNULL)
    assert proc.returncode == EXIT_EARLY, proc.stdout + proc.stderr
    assert "source_truncated" in proc.stdout
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    read = doc["counts"]["source_frames_read"]
    assert doc["reason"] == "source_truncated" and doc["counts"]["source_frames_promised"] == 40
    assert 15 <= read < 40 and h5["frames"]["n_images"] == read and doc["gaps"] == []
