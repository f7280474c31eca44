"""Extremes through the whole pipeline (real processes and sockets)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from gelstream.stream.sinks.readback import read_h5
from tests.stream_helpers import write_scene


def test_frames_smaller_than_one_window_are_recorded_and_give_no_vectors(tmp_path):
    scene = write_scene(tmp_path, n_frames=4, height=24, width=40, rerun=False)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    h5 = read_h5(out / "run.h5")
    assert h5["attrs"]["run_stop"]["reason"] == "completed"
    assert h5["frames"]["n_images"] == 4
    assert len(h5["frames"]["index"]) == 3
    assert h5["piv"]["u"].size == 0 or not h5["piv"]["valid"].any()
    assert np.isnan(h5["metrics"]["hencky_areal"]).all()  # nothing measured is nothing, not a zero
