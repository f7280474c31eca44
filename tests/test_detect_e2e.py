"""The detectors through the real pipeline on a simulated experiment with its artefacts (issue 8)."""

import subprocess
import sys

import numpy as np

from gelstream.stream.sinks.readback import read_h5

SCENE = """\
schema_version = 1
name = "artefacts-one-wall"
pixel_size_um = 0.65
interval_s = 20.0
# no uncaging_time_s: t = 0 is found from the uncaging channel (channels = 2)

[source]
kind = "synthetic"
motion = "pinned-detach"
detach_wall = "left"
n_frames = 30
height_px = 192
width_px = 256
seed = 11
uncaging_frame = 4
detach_frame = 18
strain_rate_per_frame = 0.008
channels = 2
flash_frames = [4]
defocus_frames = [12]
bleach_per_min = 3.0
drift_px_per_frame = [0.35, -0.2]
noise_rel = 0.03
texture = "particles"
gel_width_px = 216
gel_height_px = 120

[boundary]
kind = "pinned"
left_wall_px = 19.5
right_wall_px = 235.5

[piv]
preset = "balanced"

[outputs]
rerun = false
"""


def test_one_wall_detachment_under_flash_defocus_bleach_and_drift_through_the_pipeline(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out)],
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    h5 = read_h5(out / "run.h5")
    ev = {e["kind"]: e for e in h5["events"]}
    assert "uncaging" in ev and ev["uncaging"]["frame"] == 4
    det = ev["detachment"]
    # the left wall lets go at frame 18: found at 18..20, emitted by frame 20, the wall named
    assert 18 <= det["frame"] <= 20 and det["frame"] <= det["emitted_frame"] <= 20
    assert "wall=left" in det["detail"] and 0.5 <= det["confidence"] <= 1.0
    assert not {"hourglass", "local_rupture", "global_rupture"} & set(ev)
    if "stall_end" in ev:  # the pinned contraction starts after the uncaging frame, never before
        assert ev["stall_end"]["frame"] >= 5 and ev["stall_end"]["time_s"] > 0
    # the flash (4) and the defocused frame (12) are counted and spoil their two pairs each
    summary = h5["attrs"]["run_stop"]["analysis_summary"]
    assert summary["n_bad_frames"] == 2 and summary["n_bad_flash"] == 1 and summary["n_bad_defocus"] == 1
    bad_pairs = h5["frames"]["index"][h5["metrics"]["bad_pair"] > 0]
    np.testing.assert_array_equal(bad_pairs, [4, 5, 12, 13])
