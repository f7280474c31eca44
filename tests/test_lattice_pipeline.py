"""tools/lattice_pipeline.py end to end on a tiny lattice run (so that its imports and its replay cannot break)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from gelstream.tools import lattice_pipeline as lp

SCENE = """
schema_version = 1
name = "lattice-tiny"
pixel_size_um = 1.0
interval_s = 10.0
uncaging_time_s = 0.0

[source]
kind = "lattice"
scene = "pinned-long"
size = 8
duration_s = 30.0
frames_every_s = 10.0
render_px = 128
seed = 0

[boundary]
kind = "pinned"
left_wall_px = 16.0
right_wall_px = 112.0

[metrics]
segmentation_min_contrast = 0.25
events = ["detachment"]

[piv]
preset = "balanced"
use_predictor = false
"""


def test_truth_on_points_accumulates_each_pairs_mean_change_over_its_points():
    win = np.array([[[0.0, -0.1]], [[-0.2, -0.3]], [[-0.2, -0.7]]])  # cumulative truth at 2 points, 3 pairs
    masks = [np.array([[True, True]]), np.array([[True, False]]), None]
    # steps: pair 0 mean(0, -0.1); pair 1 only point 0: -0.2; pair 2 every point: mean(0, -0.4)
    assert lp.truth_on_points(win, masks) == pytest.approx([-0.05, -0.25, -0.45])
    assert lp.truth_on_points(win, masks, skip=np.array([False, True, False])) == pytest.approx([-0.05, -0.05, -0.25])


def test_the_tool_runs_a_lattice_scene_and_its_replay_reproduces_the_run(tmp_path):
    scene = tmp_path / "tiny.toml"
    scene.write_text(SCENE)
    out = tmp_path / "out"
    assert lp.main(["--scene", str(scene), "--seeds", "1", "--out", str(out), "--json", str(tmp_path / "t.json")]) == 0
    (row,) = json.loads((tmp_path / "t.json").read_text())
    assert row["run"] == str(out / "seed1" / "run.h5") and row["pairs"] == 3
    # the replay of the run's own PIV fields through OnlineAnalysis is the live pipeline: same cum, same flags
    assert row["replay_max_diff"] == 0.0 and row["unfollowed_stored_agrees"] is True
    assert row["bnd_replay"] == row["bnd"] and row["detach_replay"] == row["detach_measured"]
    for key in ("cum", "truth", "win", "bnd", "outline", "cum_followed", "truth_followed", "cum_true_field",
                "truth_true_field"):
        assert np.isfinite(row[key]), key
    # both truths of the depinning frame are in /truth (-1: none in these 30 s)
    assert isinstance(row["detach_true"], int) and isinstance(row["detach_true_edge"], int)
    with h5py.File(row["run"], "r") as f:
        gap = f["truth/wall_gap_px"][:]
        assert gap.shape == (3,) and np.all(gap >= 0)
        first = np.flatnonzero(gap >= 6.0)
        assert f["truth"].attrs["detach_frame_edge"] == (int(f["frames/index"][first[0]]) if len(first) else -1)
        rows = f["truth/wall_gap_outline_px"][:]
        first = np.flatnonzero(rows >= 6.0)
        assert f["truth"].attrs["detach_frame_outline"] == (int(f["frames/index"][first[0]]) if len(first) else -1)
    assert row["cum_true_field"] != row["cum"]  # the true-field replay reads /truth/u, v, not the PIV's
    # --reuse evaluates the existing run again, identically
    assert lp.main(["--scene", str(scene), "--seeds", "1", "--out", str(out), "--reuse",
                    "--json", str(tmp_path / "r.json")]) == 0
    assert json.loads((tmp_path / "r.json").read_text()) == [row]
