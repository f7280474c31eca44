"""Stall time (baseline + k sd for m frames), rise time 10-90% with interpolation, phase labels."""

import numpy as np
import pytest

from gelstream.analysis.timing import StallDetector, baseline, phase_labels, rise_time, stall_time
from gelstream.errors import ConfigError


def _logistic(t, t0=100.0, tau=20.0, amp=-0.3):
    return amp / (1 + np.exp(-(t - t0) / tau))


def test_stall_time_on_a_noisy_ramp_uses_pre_uncaging_baseline():
    rng = np.random.default_rng(0)
    t = np.arange(-20, 200, 2.0)
    x = np.where(t < 50, 0.0, -0.002 * (t - 50)) + rng.normal(0, 1e-3, t.size)
    r = stall_time(t, x, k_sd=3, m_frames=3)
    b = baseline(t, x)
    assert b.n == 10 and r.baseline.n == 10
    # the ramp exceeds 3 sd (~3e-3) about 1.5 s... a few frames after t = 50
    assert 50 <= r.time_s <= 60
    assert r.threshold == pytest.approx(3 * b.sd)


def test_stall_time_falls_back_to_first_frames_and_never_fires_on_flat():
    t = np.arange(0, 100, 1.0)
    rng = np.random.default_rng(1)
    x = rng.normal(0, 1e-3, t.size)
    r = stall_time(t, x, k_sd=4, m_frames=3, baseline_frames=10)
    assert r.index == -1 and np.isnan(r.time_s) and r.baseline.n == 10


def test_m_consecutive_frames_suppress_false_alarms():
    # on pure noise with k = 3, single-sample firing is common; requiring m = 3 is rare
    rng = np.random.default_rng(2)
    fired1 = fired3 = 0
    for _ in range(300):
        t = np.arange(-5, 60, 1.0)
        x = rng.normal(size=t.size)
        fired1 += stall_time(t, x, k_sd=3, m_frames=1).index >= 0
        fired3 += stall_time(t, x, k_sd=3, m_frames=3).index >= 0
    assert fired1 > 5 * max(fired3, 1)
    assert fired3 / 300 < 0.1  # 5 baseline samples: the sd itself is noisy


def test_live_detector_matches_offline():
    rng = np.random.default_rng(3)
    for pre in (True, False):
        t = np.arange(-10 if pre else 0, 150, 1.0)
        x = np.where(t < 40, 0.0, -0.001 * (t - 40)) + rng.normal(0, 2e-4, t.size)
        off = stall_time(t, x, k_sd=3, m_frames=3, baseline_frames=8)
        det = StallDetector(k_sd=3, m_frames=3, baseline_frames=8, use_pre_uncaging=pre)
        hits = [h for i in range(t.size) if (h := det.update(i, t[i], x[i])) is not None]
        assert len(hits) == 1
        assert hits[0][0] == off.index and hits[0][1] == off.time_s
        assert 0.5 <= hits[0][2] <= 1.0


def test_one_pre_uncaging_sample_falls_back_to_the_first_frames():
    t = np.arange(-1.0, 40.0)
    rng = np.random.default_rng(7)
    x = rng.normal(0, 1e-3, t.size)
    x[20:] -= 0.05
    off = stall_time(t, x, k_sd=3, m_frames=2, baseline_frames=6)
    assert off.baseline.n == 6
    det = StallDetector(k_sd=3, m_frames=2, baseline_frames=6, use_pre_uncaging=True)
    hits = [h for i in range(t.size) if (h := det.update(i, t[i], x[i])) is not None]
    assert det.baseline.n == 6 and hits[0][0] == off.index == 20


def test_stall_nan_samples_break_runs_and_bad_params():
    t = np.arange(0, 20, 1.0)
    x = np.zeros(20)
    x[:5] = [0, 1e-3, -1e-3, 0, 1e-3]
    x[10:] = 1.0
    x[11] = np.nan
    r = stall_time(t, x, m_frames=3)
    assert r.index == 12
    with pytest.raises(ConfigError, match="stall_k_sd"):
        stall_time(t, x, k_sd=0)
    with pytest.raises(ConfigError, match="baseline_frames"):
        StallDetector(baseline_frames=1)


def test_stall_single_frame_and_all_nan():
    r = stall_time(np.array([0.0]), np.array([0.0]))
    assert r.index == -1 and np.isnan(r.baseline.sd)
    r2 = stall_time(np.arange(10.0), np.full(10, np.nan))
    assert r2.index == -1


def test_rise_time_interpolates_a_logistic():
    t = np.arange(0, 400, 5.0)
    x = _logistic(t)
    r = rise_time(t, x)
    # exact 10-90% time of a logistic: 2 tau ln 9 (the plateau is ~ -0.3 at the end)
    assert r.rise_time_s == pytest.approx(2 * 20 * np.log(9), rel=0.02)
    assert r.plateau == pytest.approx(-0.3, rel=1e-3)
    lin = rise_time(np.array([0.0, 1, 2, 3, 4, 5, 6, 7]), np.array([0.0, 1, 2, 3, 4, 10, 10, 10]))
    # start 0, plateau 10: 10% at t=1, 90% between t=4 (4) and t=5 (10): 4 + 5/6
    assert lin.t10_s == pytest.approx(1.0) and lin.t90_s == pytest.approx(4 + 5 / 6)


def test_rise_time_undefined_cases():
    assert np.isnan(rise_time(np.arange(5.0), np.zeros(5)).rise_time_s)
    assert np.isnan(rise_time(np.arange(1.0), np.zeros(1)).rise_time_s)
    assert np.isnan(rise_time(np.arange(5.0), np.full(5, np.nan)).rise_time_s)
    with pytest.raises(ConfigError):
        rise_time(np.arange(5.0), np.arange(5.0), low=0.9, high=0.1)


def test_phase_labels():
    t = np.arange(0, 10.0)
    p = phase_labels(t, stall_time_s=3.0, t90_s=7.0)
    np.testing.assert_array_equal(p, [0, 0, 0, 1, 1, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(phase_labels(t, stall_time_s=np.nan, t90_s=np.nan), np.zeros(10))
    np.testing.assert_array_equal(phase_labels(t, stall_time_s=3.0, t90_s=np.nan)[3:], np.ones(7))
