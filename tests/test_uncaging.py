"""t = 0 from the data: the uncaging step (at frame 0, in the middle, absent), the flash, online = offline."""

from __future__ import annotations

import numpy as np
import pytest

from gelstream.acquisition import SyntheticSource
from gelstream.analysis.uncaging import UncagingClock, find_flash, find_step, find_uncaging, noise_sd
from gelstream.stream.scene import SyntheticSourceConfig


def _signals(uncaging_frame: int, *, n: int = 24, channels: int = 2, **kw: object) -> np.ndarray:
    cfg = SyntheticSourceConfig(kind="synthetic", motion="free", height_px=64, width_px=80, n_frames=n, seed=5,
                                channels=channels, uncaging_frame=uncaging_frame, detach_frame=n + 1,
                                bleach_per_min=kw.pop("bleach_per_min", 4.0), noise_rel=kw.pop("noise_rel", 0.05),
                                **kw)
    return np.array([f.uncaging_signal for f in SyntheticSource(cfg, interval_s=20.0)])


def _online(x: np.ndarray, method: str = "channel") -> UncagingClock:
    clock = UncagingClock(method)  # type: ignore[arg-type]
    decided = [i for i, v in enumerate(x) if clock.update(i, v, 20.0 * i) is not None]
    assert len(decided) <= 1  # decides once
    return clock


@pytest.mark.parametrize("frame", [1, 2, 11, 21])
def test_step_in_the_uncaging_channel_is_found_at_its_frame(frame):
    x = _signals(frame)
    hit = find_step(x)
    assert hit is not None and hit.frame == frame and hit.emitted_at == frame + 1
    assert 0.5 <= hit.confidence <= 1.0
    clock = _online(x)
    assert clock.frame == frame and clock.emitted_frame == frame + 1
    assert clock.offset_s == 20.0 * frame and clock.time_s(20.0 * frame) == 0.0 and clock.time_s(0.0) < 0


@pytest.mark.parametrize("case", ["at_frame_0", "absent"])
def test_no_false_step_when_it_is_at_frame_0_or_absent(case):
    x = _signals(0 if case == "at_frame_0" else 99, bleach_per_min=8.0, noise_rel=0.1)
    assert x[-1] < x[0]  # bleaching is there
    assert find_step(x) is None
    clock = _online(x)
    assert clock.frame is None and clock.offset_s == 0.0 and clock.time_s(40.0) == 40.0  # t = 0 at the first frame
    assert clock.summary()["found"] is False and "no uncaging found" in clock.summary()["note"]


def test_a_flash_in_the_uncaging_channel_is_no_step_but_marks_the_uncaging_and_a_dip_is_nothing():
    rng = np.random.default_rng(0)
    x = 1000.0 * 0.99 ** np.arange(30) + rng.normal(0, 2.0, 30)
    flashy = x.copy()
    flashy[10] *= 3.0  # one bright frame (the UV flash excites the channel), back at once
    dip = x.copy()
    dip[15:] *= 0.8
    assert find_step(flashy) is None and find_step(dip) is None
    clock = _online(flashy)
    assert clock.frame == 10 and clock.emitted_frame == 11 and clock.result.method == "flash"
    assert "flash in the uncaging channel" in clock.summary()["note"]
    assert _online(dip).frame is None and find_uncaging(dip) is None
    both = flashy.copy()
    both[10:] += 200.0  # flash and step at once: the step
    assert _online(both).frame == 10 and _online(both).result.method == "channel"


def test_noise_sets_the_threshold_of_a_small_step():
    rng = np.random.default_rng(1)
    base = np.r_[np.full(10, 1000.0), np.full(10, 1080.0)]  # an 8 % step
    quiet, loud = base + rng.normal(0, 2.0, 20), base + rng.normal(0, 25.0, 20)
    assert noise_sd(quiet[:10]) == pytest.approx(2.0, rel=0.6)
    assert find_step(quiet).frame == 10
    assert find_step(loud) is None  # 80 counts is not 6 SDs of 25-count noise: no claim


def test_online_and_offline_agree_on_random_series():
    rng = np.random.default_rng(2)
    for trial in range(40):
        n, s = 30, int(rng.integers(1, 40))
        x = 500.0 + rng.normal(0, rng.uniform(0.5, 20.0), n) - np.arange(n) * rng.uniform(0, 3.0)
        x[s:] += rng.uniform(0, 150.0)
        if trial % 3 == 0:
            x[int(rng.integers(0, n))] *= rng.uniform(1.0, 3.0)  # a flash, sometimes
        off = find_uncaging(x)
        clock = _online(x)
        assert (off.frame if off else None) == clock.frame, trial
        assert (off.emitted_at if off else None) == clock.emitted_frame, trial


@pytest.mark.parametrize("flash", [0, 7])
def test_a_flash_in_the_analysed_channel_marks_the_uncaging(flash):
    x = _signals(flash, channels=1, flash_frames=[flash], bleach_per_min=5.0)
    hit = find_flash(x)
    assert hit is not None and hit.frame == flash and hit.emitted_at == flash + 1
    assert find_uncaging(x, method="flash").frame == flash
    clock = _online(x, "flash")
    assert clock.frame == flash and clock.emitted_frame == flash + 1
    assert find_flash(_signals(0, channels=1, bleach_per_min=5.0)) is None  # none without a flash
    assert find_step(x) is None  # a flash is not a step


def test_scene_and_none_keep_the_source_times():
    for method in ("scene", "none"):
        clock = _online(np.r_[np.full(5, 100.0), np.full(5, 300.0)], method)
        assert clock.frame is None and clock.time_s(12.5) == 12.5
    with pytest.raises(ValueError, match="method"):
        UncagingClock("guess")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="confirm"):
        find_step([1.0, 2.0], confirm=0)
