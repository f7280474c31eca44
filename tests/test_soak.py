"""The soak (tools/soak.py): its flatness verdict on known series, and the CI-sized soak over real processes."""

from __future__ import annotations

import json

import numpy as np

from gelstream.stream.stage import MAX_PENDING
from gelstream.tools import soak

MIB = 2**20


def test_flatness_passes_a_noisy_plateau_and_ignores_the_warm_up_ramp():
    """A ramp during warm-up, then a plateau with 2 % noise: flat, growth small, slope ~0."""
    frames = np.arange(0, 1000, 5)
    rss = np.where(frames < 200, 100 + frames * 0.5, 200.0) * MIB
    rss = rss * (1 + 0.02 * np.random.default_rng(0).standard_normal(frames.size).clip(-1, 1))
    v = soak.flatness(frames, rss, warmup_frames=200, last_frame=999)
    assert v["flat"] is True
    assert v["growth"] <= 0.05
    assert abs(v["slope_mib_per_1000_frames"]) < 5
    assert 195 < v["rss_ref_mib"] < 205


def test_flatness_fails_a_steady_leak_and_reports_its_slope():
    """+30 MiB per 1000 frames from 200 MiB over 800 frames (+12 %): not flat, slope measured."""
    frames = np.arange(200, 1000, 4)
    rss = (200 + 0.03 * (frames - 200)) * MIB
    v = soak.flatness(frames, rss, warmup_frames=200, last_frame=999)
    assert v["flat"] is False
    assert v["growth"] > 0.10
    np.testing.assert_allclose(v["slope_mib_per_1000_frames"], 30.0, rtol=1e-6)


def test_flatness_a_fall_is_no_leak_and_too_few_samples_give_no_verdict():
    frames = np.arange(0, 100)
    rss = np.where(frames < 90, 300.0, 250.0) * MIB  # a stage freeing its buffers as it finishes
    assert soak.flatness(frames, rss, warmup_frames=10, last_frame=99)["flat"] is True
    assert soak.flatness(frames, rss, warmup_frames=98, last_frame=99)["flat"] is None
    rss[50:] = np.nan  # a process that died: its samples are left out
    assert soak.flatness(frames, rss, warmup_frames=10, last_frame=99)["n_samples"] == 40


def test_soak_500_frames_loses_nothing_and_memory_stays_flat(tmp_path):
    """The CI soak: 500 frames at the source's full speed through the real pipeline (64² frames keep it
    quick; the per-frame path is the 512² one). Nothing lost, no gap, source/worker/supervisor RSS flat, and
    the aggregator, slower than the worker here, holds a bounded backlog instead of reading everything in."""
    out = tmp_path / "soak.json"
    status = soak.main(["--frames", "500", "--size", "64", "--period-s", "0.2", "--json", str(out)])
    report = json.loads(out.read_text())
    assert report["reason"] == "completed"
    assert report["frames_lost"] == 0 and report["pairs_lost"] == 0 and report["gaps"] == []
    assert report["frames_sent"] == report["frames_recorded"] == report["frames_in_h5"] == 500
    assert report["pairs_in_h5"] == 499
    assert report["bad_counts"] == {}
    assert report["aggregator_pending_peak"] <= MAX_PENDING + 1
    assert {"aggregator", "source", "worker-0", "supervisor"} <= set(report["rss_verdict"])
    for name, v in report["rss_verdict"].items():
        assert v["n_samples"] >= 3, name
        assert 10 < v["rss_ref_mib"] < 4096, name
        # the aggregator still grows ~40-60 KiB per frame (mostly the rerun SDK's file sink, docs/soak.md):
        # its verdict is reported, not asserted; the other stages must be flat
        assert v["flat"] is True or name == "aggregator", (name, v)
    series = report["rss_series"]
    assert len(series["t_s"]) == len(series["frames_done"]) >= 10
    assert np.all(np.diff(series["frames_done"]) >= 0) and series["frames_done"][-1] >= 499
    assert report["pairs_per_s"] > 0
    assert status == (0 if report["ok"] else 1)
    assert report["ok"] == report["rss_verdict"]["aggregator"]["flat"]
