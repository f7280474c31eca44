"""Stall time (baseline + k sd for m frames), rise time 10-90% with interpolation, phase labels."""

import numpy as np
import pytest

from gelstream.analysis.timing import (
    NEVER_LEFT,
    NO_PRE_UNCAGING,
    PHASES,
    PhaseTracker,
    StallDetector,
    baseline,
    pair_mid_time,
    phase_labels,
    rise_time,
    stall_time,
)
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


def test_without_pre_uncaging_frames_the_stall_is_nan_with_the_reason():
    # a free gel contracting from t = 0: no noise floor exists, so no stall time is made up
    t = np.arange(0, 100, 1.0)
    rng = np.random.default_rng(1)
    x = -0.003 * (1 - np.exp(-t / 20)) + rng.normal(0, 1e-4, t.size)
    r = stall_time(t, x, k_sd=3, m_frames=3)
    assert r.index == -1 and np.isnan(r.time_s) and r.reason == NO_PRE_UNCAGING and r.baseline.n == 0
    one = stall_time(np.arange(-1.0, 40.0), x[:41])  # one pre-uncaging sample: no SD
    assert one.reason == NO_PRE_UNCAGING and one.baseline.n == 1
    flat = stall_time(np.arange(-10.0, 60.0), rng.normal(0, 1e-3, 70), k_sd=4)
    assert flat.index == -1 and flat.reason == NEVER_LEFT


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


def test_live_detector_matches_offline_and_skips_bad_samples():
    rng = np.random.default_rng(3)
    t = np.arange(-10, 150, 1.0)
    x = np.where(t < 40, 0.0, -0.001 * (t - 40)) + rng.normal(0, 2e-4, t.size)
    bad = np.zeros(t.size, bool)
    bad[[3, 25, 60]] = True
    x[bad] = 0.5  # a flash: garbage, flagged bad
    off = stall_time(t, x, k_sd=3, m_frames=3, bad=bad)
    det = StallDetector(k_sd=3, m_frames=3)
    hits = [h for i in range(t.size) if (h := det.update(i, t[i], x[i], bad=bool(bad[i]))) is not None]
    assert len(hits) == 1
    assert hits[0][0] == off.index and hits[0][1] == off.time_s and off.reason == ""
    assert 40 <= off.time_s <= 45 and off.baseline.n == 9  # the bad pre-uncaging sample is not in the floor
    assert 0.5 <= hits[0][2] <= 1.0
    unflagged = stall_time(t, x, k_sd=3, m_frames=3)  # a flash in the floor inflates its SD 100-fold
    assert unflagged.baseline.sd > 100 * off.baseline.sd
    # ... but m frames must be on one side: +, -, + is no systematic deviation
    y = np.zeros(20)
    y[12:15] = [1.0, -1.0, 1.0]
    assert stall_time(np.arange(-5.0, 15.0), y + rng.normal(0, 1e-3, 20), m_frames=3).index == -1


def test_stall_nan_samples_break_runs_and_bad_params():
    t = np.arange(-5, 15, 1.0)
    x = np.zeros(20)
    x[:5] = [0, 1e-3, -1e-3, 0, 1e-3]
    x[10:] = 1.0
    x[11] = np.nan
    r = stall_time(t, x, m_frames=3)
    assert r.index == 12
    with pytest.raises(ConfigError, match="stall_k_sd"):
        stall_time(t, x, k_sd=0)
    with pytest.raises(ConfigError, match="sd_floor"):
        StallDetector(sd_floor=-1.0)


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


def test_phase_labels_one_definition_live_and_offline():
    # lag (no motion), then a contraction rate that peaks and decays to 5 % of its peak
    step = np.r_[np.zeros(10), -0.01 * np.exp(-np.arange(30) / 5.0)]
    p = phase_labels(step, stall_index=10, m_frames=3)
    assert (p[:10] == PHASES["lag"]).all() and p[10] == PHASES["contraction"]
    # the 3-pair mean of |step| falls below 10 % of its peak when exp(-(k-2)/5) < 0.1... about k = 13
    first_stat = int(np.flatnonzero(p == PHASES["stationary"])[0])
    k = np.arange(30)
    mean3 = np.array([np.mean(np.abs(step[10:][max(0, j - 2): j + 1])) for j in k])
    expect = 10 + int(np.flatnonzero((mean3 < 0.1 * mean3.max()) & (k >= 5))[0])
    assert first_stat == expect and (p[first_stat:] == PHASES["stationary"]).all()
    live = PhaseTracker(m_frames=3)
    got = []
    for i, s_ in enumerate(step):
        if i == 10:
            live.start_contraction()
        got.append(live.update(s_))
    np.testing.assert_array_equal(got, p)
    np.testing.assert_array_equal(phase_labels(step, stall_index=-1), np.zeros(40))


def test_pair_mid_time():
    assert pair_mid_time(10.0, 2.0) == 9.0
    np.testing.assert_array_equal(pair_mid_time(np.array([2.0, 4.0]), 2.0), [1.0, 3.0])


def test_a_late_t0_rebases_the_live_detector_onto_the_pre_uncaging_samples():
    # t = 0 found from the data at frame 12 (arrival of frame 13): until then the times were since frame 0
    rng = np.random.default_rng(5)
    t_true = np.arange(-10.0, 40.0)
    x = np.where(t_true < 5, 0.0, -0.002 * (t_true - 5)) + rng.normal(0, 2e-4, t_true.size)
    off = stall_time(t_true, x, k_sd=3, m_frames=3)
    det = StallDetector(k_sd=3, m_frames=3)
    provisional = t_true + 10.0  # every time >= 0: no baseline known yet
    for i in range(13):
        assert det.update(i, provisional[i], x[i]) is None
    assert det.rebase(10.0) is None  # the stall (t = 5 s, sample 15) is still ahead
    hits = [h for i in range(13, t_true.size) if (h := det.update(i, t_true[i], x[i])) is not None]
    assert hits[0][:2] == (off.index, off.time_s) and off.time_s >= 5
    # found later than the stall end: the replay finds it among the samples already seen
    det = StallDetector(k_sd=3, m_frames=3)
    for i in range(30):
        det.update(i, provisional[i], x[i])
    assert det.rebase(10.0)[:2] == (off.index, off.time_s)
