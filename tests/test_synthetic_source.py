"""Simulated camera: deterministic texture, exact ground truth, the three motions."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from gelstream.acquisition import SyntheticSource, open_source
from gelstream.acquisition.synthetic import SIGNAL_COUNTS, SyntheticCamera, step_hencky
from gelstream.stream.scene import SyntheticSourceConfig, scene_from_dict


def _cfg(**kw: object) -> SyntheticSourceConfig:
    base = {"kind": "synthetic", "height_px": 96, "width_px": 128, "n_frames": 12, "seed": 3, "noise_rel": 0.0}
    return SyntheticSourceConfig(**{**base, **kw})


def _interp(field: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return cv2.remap(
        field, x.astype(np.float32), y.astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


def _source_points(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel x of frame i, the point p of frame i-1 with p + d(p) = x (fixed point on the truth field)."""
    yy, xx = np.mgrid[0 : u.shape[0], 0 : u.shape[1]].astype(np.float64)
    px, py = xx.copy(), yy.copy()
    for _ in range(30):
        px, py = xx - _interp(u, px, py), yy - _interp(v, px, py)
    return px, py


def test_deterministic_from_seed_and_uint16():
    a = [f.image for f in SyntheticSource(_cfg(noise_rel=0.05))]
    b = [f.image for f in SyntheticSource(_cfg(noise_rel=0.05))]
    c = [f.image for f in SyntheticSource(_cfg(noise_rel=0.05, seed=4))]
    assert all(x.dtype == np.uint16 and x.shape == (96, 128) for x in a)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[0], c[0])


def test_texture_has_fluorescence_like_contrast():
    img = next(iter(SyntheticSource(_cfg()))).image.astype(np.float64)
    assert img.std() > 0.05 * SIGNAL_COUNTS  # structure, not a flat field
    gy, gx = np.gradient(img)
    assert np.median(np.hypot(gx, gy)) > 0.003 * SIGNAL_COUNTS  # texture everywhere, PIV can lock on


@pytest.mark.parametrize("motion", ["free", "pinned-detach"])
def test_warping_previous_frame_by_true_field_gives_next_frame(motion):
    cam = SyntheticCamera(_cfg(motion=motion, strain_rate_per_frame=0.05, detach_frame=5))
    inner = (slice(12, -12), slice(12, -12))
    for i in (1, 2, 5, 6):
        prev, cur = cam.clean(i - 1), cam.clean(i)
        t = cam.truth(i)
        errs = []
        for factor in (1.0, 0.5):  # the true field, and half of it
            px, py = _source_points(factor * t["u_px"], factor * t["v_px"])
            warped = cv2.remap(prev, px.astype(np.float32), py.astype(np.float32), cv2.INTER_CUBIC)
            errs.append(float(np.abs(warped - cur)[inner].mean()))
        assert errs[0] < 0.005, (i, errs)  # interpolation error of the sampled frame only
        if np.abs(t["u_px"]).max() > 0.5:
            assert errs[0] < 0.5 * errs[1], (i, errs)  # the true field, not any field, explains the motion


def test_true_per_step_strain_matches_the_true_field_gradient():
    cam = SyntheticCamera(_cfg(motion="pinned-detach", strain_rate_per_frame=0.03, detach_frame=4))
    for i in range(1, cam.n_frames):
        t = cam.truth(i)
        uy, ux = np.gradient(t["u_px"].astype(np.float64))
        vy, vx = np.gradient(t["v_px"].astype(np.float64))
        J = (1 + ux) * (1 + vy) - uy * vx
        assert np.mean(0.5 * np.log(J)) == pytest.approx(t["mean_areal_hencky"], rel=1e-4, abs=1e-9)


def test_composed_steps_take_frame_zero_to_frame_n():
    """Cumulative consistency: chaining the per-step truths maps frame 0 onto frame n."""
    cam = SyntheticCamera(_cfg(motion="free", strain_rate_per_frame=0.04, n_frames=8))
    n = 7
    yy, xx = np.mgrid[0:96, 0:128].astype(np.float64)
    px, py = xx.copy(), yy.copy()  # pixel of frame n, traced back step by step
    for i in range(n, 0, -1):
        t = cam.truth(i)
        qx, qy = px.copy(), py.copy()
        for _ in range(30):
            qx, qy = px - _interp(t["u_px"], qx, qy), py - _interp(t["v_px"], qx, qy)
        px, py = qx, qy
    warped = cv2.remap(cam.clean(0), px.astype(np.float32), py.astype(np.float32), cv2.INTER_CUBIC)
    inner = (slice(16, -16), slice(16, -16))
    assert np.abs(warped - cam.clean(n))[inner].mean() < 0.005
    total = float(np.sum([cam.truth(i)["mean_areal_hencky"] for i in range(1, n + 1)]))
    assert total < -0.1  # it really moved: a 10% areal contraction


def test_still_motion_has_zero_truth_and_only_noise():
    frames = list(SyntheticSource(_cfg(motion="still", noise_rel=0.02)))
    for f in frames:
        assert not f.truth["u_px"].any() and not f.truth["v_px"].any()
        assert f.truth["mean_areal_hencky"] == 0.0 and f.truth["detached"] is False
    diff = frames[5].image.astype(np.float64) - frames[4].image.astype(np.float64)
    assert diff.std() == pytest.approx(np.sqrt(2) * 0.02 * SIGNAL_COUNTS, rel=0.1)


def test_free_contraction_rises_to_a_plateau():
    h = step_hencky("free", n_frames=200, rate=0.004, detach_frame=30)
    assert h[0] == 0 and h[1] == pytest.approx(-0.004)
    assert np.all(np.diff(h[1:]) > 0)  # contraction slows down
    cum = np.cumsum(h)
    assert abs(cum[-1] - cum[-20]) < 1e-3 * abs(cum[-1])  # plateau


def test_pinned_then_detach_truth():
    src = SyntheticSource(_cfg(motion="pinned-detach", detach_frame=6, n_frames=12, strain_rate_per_frame=0.01))
    assert {k: src.truth_meta[k] for k in ("kind", "detach_frame", "detach_wall", "uncaging_frame")} == {
        "kind": "pinned-detach", "detach_frame": 6, "detach_wall": "both", "uncaging_frame": 0}
    frames = list(src)
    h = np.array([f.truth["mean_areal_hencky"] for f in frames])
    assert [f.truth["detached"] for f in frames] == [i >= 6 for i in range(12)]
    assert np.all(np.abs(h[1:6]) <= 0.1 * 0.01 + 1e-15)  # stalled against the walls
    assert h[6] == pytest.approx(-0.01)  # lets go: fast contraction
    assert np.all(np.abs(h[6:]) > np.abs(h[5]))
    no_detach = SyntheticSource(_cfg(motion="pinned-detach", detach_frame=50, n_frames=12))
    assert no_detach.truth_meta["detach_frame"] is None


def test_open_source_times_and_no_clipping_at_defaults():
    scene = scene_from_dict(
        {
            "source": {"kind": "synthetic", "n_frames": 5, "height_px": 64, "width_px": 64},
            "interval_s": 2.0,
            "uncaging_time_s": 4.0,
        }
    )
    src = open_source(scene)
    frames = list(src)
    assert [f.time_s for f in frames] == [-4.0, -2.0, 0.0, 2.0, 4.0]
    assert src.counts["clipped_pixels"] == 0 and src.counts["frames"] == 5
    assert src.interval_s == 2.0 and src.n_frames == 5


def test_extreme_contraction_keeps_the_texture_bounded_and_shows_the_gel_edge():
    cam = SyntheticCamera(_cfg(motion="free", strain_rate_per_frame=0.1, n_frames=400))
    assert cam.texture.shape == ((96 + 2 * 64) * 2, (128 + 2 * 64) * 2)  # padding capped at half a frame
    last = cam.clean(cam.n_frames - 1)  # linear scale exp(-2.5): the gel is now smaller than the frame
    assert float(cam.scale[-1]) < 0.1
    assert last[0, 0] == 0.0 and last[48, 64] > 0.0  # dark outside the gel, texture at the centre
    truth = cam.truth(cam.n_frames - 1)
    assert np.isfinite(truth["u_px"]).all()


def test_tiny_frames_and_two_frames():
    frames = list(SyntheticSource(_cfg(height_px=16, width_px=16, n_frames=2, motion="free")))
    assert [f.image.shape for f in frames] == [(16, 16), (16, 16)]
    assert frames[1].truth["mean_areal_hencky"] < 0


def test_finite_gel_body_stays_on_the_walls_until_it_detaches():
    cam = SyntheticCamera(
        _cfg(motion="pinned-detach", strain_rate_per_frame=0.02, detach_frame=6, n_frames=14, height_px=96,
             width_px=128, gel_width_px=112, gel_height_px=60)
    )
    def extent(img: np.ndarray, axis: int) -> float:
        profile = img.mean(axis=axis)
        return float(np.count_nonzero(profile > 0.5 * profile.max()))

    w = [extent(cam.clean(i), 0) for i in range(14)]
    hgt = [extent(cam.clean(i), 1) for i in range(14)]
    assert cam.clean(0)[2, 2] < 0.01 and cam.clean(0)[48, 64] > 0.2  # dark background, bright gel
    assert w[0] == pytest.approx(112, abs=2) and hgt[0] == pytest.approx(60, abs=2)
    assert w[5] == pytest.approx(w[0], abs=1)  # pinned: the edges stay on the walls
    assert hgt[5] < hgt[0] - 1  # ... while the gel contracts between them
    assert w[13] < w[5] - 5  # detached: the edges leave the walls
    # the area seen in the image follows the true accumulated areal strain
    area_ratio = w[13] * hgt[13] / (w[0] * hgt[0])
    true_ratio = np.exp(2 * sum(cam.truth(i)["mean_areal_hencky"] for i in range(1, 14)))
    assert area_ratio == pytest.approx(true_ratio, rel=0.05)
