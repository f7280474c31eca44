"""The simulated uncaging experiment: each artefact is visibly in the frames, the truth stays exact."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import tifffile

from gelstream.acquisition import SyntheticSource
from gelstream.acquisition.recording import truth_path, write_recording
from gelstream.acquisition.synthetic import (
    BACKGROUND_COUNTS,
    SIGNAL_COUNTS,
    UNCAGING_PRE_LEVEL,
    SyntheticCamera,
    robust_mean,
)
from gelstream.errors import OutputExistsError
from gelstream.stream.scene import SyntheticSourceConfig

from .test_synthetic_source import _source_points


def _cfg(**kw: object) -> SyntheticSourceConfig:
    base = {"kind": "synthetic", "height_px": 96, "width_px": 128, "n_frames": 12, "seed": 3, "noise_rel": 0.0}
    return SyntheticSourceConfig(**{**base, **kw})


def _warp_error(cam: SyntheticCamera, i: int, factor: float = 1.0) -> float:
    t = cam.truth(i)
    px, py = _source_points(factor * t["u_px"], factor * t["v_px"])
    warped = cv2.remap(cam.clean(i - 1), px.astype(np.float32), py.astype(np.float32), cv2.INTER_CUBIC)
    return float(np.abs(warped - cam.clean(i))[12:-12, 12:-12].mean())


def _extent(img: np.ndarray, axis: int) -> np.ndarray:
    """Columns (axis=0) or rows (axis=1) of the bright body, as a boolean profile."""
    profile = img.mean(axis=axis)
    return profile > 0.5 * profile.max()


def _rows_at(img: np.ndarray, col: int) -> int:
    column = cv2.GaussianBlur(img, (0, 0), 2.0)[:, col - 2 : col + 3].mean(axis=1)
    return int(np.count_nonzero(column > 0.15))


MOTIONS = [
    {"motion": "pinned-holds"},
    {"motion": "hourglass"},
    {"motion": "pinned-detach", "detach_wall": "left"},
    {"motion": "pinned-detach", "detach_wall": "right", "drift_px_per_frame": (0.4, -0.3)},
    {"motion": "free", "uncaging_frame": 3, "drift_px_per_frame": (0.5, 0.25)},
    {"motion": "still", "drift_px_per_frame": (-0.5, 0.5)},
]


@pytest.mark.parametrize("kw", MOTIONS, ids=lambda kw: "-".join(str(v) for v in kw.values()))
def test_the_true_field_explains_every_step(kw):
    cam = SyntheticCamera(_cfg(strain_rate_per_frame=0.05, detach_frame=5, **kw))
    for i in (1, 4, 5, 6, 9):
        err = _warp_error(cam, i)
        assert err < 0.005, (i, err)
        t = cam.truth(i)
        if np.abs(t["u_px"]).max() + np.abs(t["v_px"]).max() > 0.5:
            assert err < 0.5 * _warp_error(cam, i, 0.5), i  # the true field, not any field


@pytest.mark.parametrize("motion", ["hourglass", "pinned-holds"])
def test_mean_strain_truth_is_the_mean_of_the_true_field_jacobian(motion):
    cam = SyntheticCamera(_cfg(motion=motion, strain_rate_per_frame=0.04, drift_px_per_frame=(0.3, 0.2)))
    for i in range(1, cam.n_frames):
        t = cam.truth(i)
        uy, ux = np.gradient(t["u_px"].astype(np.float64))
        vy, vx = np.gradient(t["v_px"].astype(np.float64))
        J = (1 + ux) * (1 + vy) - uy * vx
        assert np.mean(0.5 * np.log(J)) == pytest.approx(t["mean_areal_hencky"], rel=2e-3, abs=1e-7)


def test_hourglass_necks_at_the_mid_column_while_the_walls_hold():
    cam = SyntheticCamera(_cfg(motion="hourglass", strain_rate_per_frame=0.04, gel_width_px=112, gel_height_px=60))
    first, last = cam.clean(0), cam.clean(cam.n_frames - 1)
    assert np.array_equal(_extent(first, 0), _extent(last, 0))  # the walls hold: the width does not change
    mid, near_wall = 64, 64 - 50
    assert _rows_at(first, mid) == pytest.approx(60, abs=3)
    assert _rows_at(last, mid) < _rows_at(first, mid) - 10  # necks at the middle
    assert abs(_rows_at(last, near_wall) - _rows_at(first, near_wall)) <= 2  # not at the walls
    t = cam.truth(3)
    assert np.ptp(t["v_px"][:, mid]) > 5 * np.ptp(t["v_px"][:, near_wall])  # non-affine
    assert not t["u_px"].any()
    assert SyntheticSource(_cfg(motion="hourglass")).truth_meta["detach_frame"] is None


def test_pinned_holds_contracts_along_the_walls_and_never_lets_go():
    src = SyntheticSource(_cfg(motion="pinned-holds", strain_rate_per_frame=0.04, gel_width_px=112,
                               gel_height_px=60, n_frames=16))
    frames = list(src)
    assert src.truth_meta["detach_frame"] is None and src.truth_meta["kind"] == "pinned-holds"
    assert not any(f.truth["detached"] for f in frames)
    assert all(not f.truth["u_px"].any() for f in frames)  # nothing moves normal to the walls
    cam = src.camera
    assert np.array_equal(_extent(cam.clean(0), 0), _extent(cam.clean(15), 0))
    assert np.count_nonzero(_extent(cam.clean(15), 1)) < np.count_nonzero(_extent(cam.clean(0), 1)) - 10


@pytest.mark.parametrize("wall", ["left", "right"])
def test_one_wall_detachment_moves_the_gel_edge_away_from_that_wall_only(wall):
    cam = SyntheticCamera(_cfg(motion="pinned-detach", detach_wall=wall, detach_frame=4, strain_rate_per_frame=0.04,
                               gel_width_px=112, gel_height_px=60, n_frames=14))
    cols0, cols = np.flatnonzero(_extent(cam.clean(3), 0)), np.flatnonzero(_extent(cam.clean(13), 0))
    moved_left, moved_right = cols[0] - cols0[0], cols0[-1] - cols[-1]
    held, gone = (moved_right, moved_left) if wall == "left" else (moved_left, moved_right)
    assert abs(held) <= 1 and gone > 8, (moved_left, moved_right)
    assert cam.truth(4)["detached"] and not cam.truth(3)["detached"]


def test_nothing_moves_before_uncaging_and_the_timeline_is_absolute():
    src = SyntheticSource(_cfg(motion="pinned-detach", uncaging_frame=4, detach_frame=8, strain_rate_per_frame=0.02,
                               channels=2, noise_rel=0.02))
    frames = list(src)
    cam = src.camera
    for i in range(1, 5):
        assert frames[i].truth["mean_areal_hencky"] == 0.0 and not frames[i].truth["v_px"].any()
        assert np.array_equal(cam.clean(i), cam.clean(0))
    assert frames[5].truth["mean_areal_hencky"] == pytest.approx(-0.002)  # pinned phase from uncaging on
    assert frames[8].truth["mean_areal_hencky"] == pytest.approx(-0.02) and frames[8].truth["detached"]
    assert src.truth_meta["uncaging_frame"] == 4 and src.truth_meta["detach_frame"] == 8
    with pytest.raises(ValueError, match=r"detach_frame=4 must be > source\.uncaging_frame=4"):
        _cfg(uncaging_frame=4, detach_frame=4)


def test_uncaging_channel_steps_up_at_the_uncaging_frame():
    src = SyntheticSource(_cfg(motion="still", uncaging_frame=5, channels=2, noise_rel=0.05, bleach_per_min=3.0),
                          interval_s=20.0)
    frames = list(src)
    sig = np.array([f.uncaging_signal for f in frames])
    assert np.all(np.abs(np.diff(sig[:5])) < 0.02 * sig[0])  # flat before (bleaching, noise only)
    assert sig[5] - sig[4] > 0.5 * (1 - UNCAGING_PRE_LEVEL) / UNCAGING_PRE_LEVEL * (sig[4] - 600.0)
    assert np.all(np.abs(np.diff(sig[5:])) < 0.02 * sig[5])
    img1 = src.camera.uncaging_image(7)
    assert img1.dtype == np.uint16 and img1.mean() < 0.5 * frames[7].image.mean()  # dim
    one = list(SyntheticSource(_cfg(motion="still", n_frames=3)))
    assert one[1].uncaging_signal == pytest.approx(robust_mean(one[1].image))  # no channel: the analysed image


def test_flash_frame_is_abnormally_bright_and_saturates_with_the_truth_unchanged():
    src = SyntheticSource(_cfg(motion="free", flash_frames=[4], strain_rate_per_frame=0.03))
    plain = list(SyntheticSource(_cfg(motion="free", strain_rate_per_frame=0.03)))
    frames = list(src)
    means = np.array([f.image.mean() for f in frames])
    assert means[4] > 3 * np.median(means)
    assert np.count_nonzero(frames[4].image == 65535) > 0 and src.counts["saturated_pixels"] > 0
    assert src.counts["clipped_pixels"] == 0
    assert frames[4].truth["flash"] and not frames[3].truth["flash"]
    for a, b in zip(frames, plain, strict=True):
        assert np.array_equal(a.truth["u_px"], b.truth["u_px"]) and np.array_equal(a.truth["v_px"], b.truth["v_px"])
        if a.index != 4:
            assert np.array_equal(a.image, b.image)


def test_defocused_frame_is_blurred_with_lower_contrast():
    frames = list(SyntheticSource(_cfg(motion="still", defocus_frames=[6], noise_rel=0.0)))

    def sharpness(img: np.ndarray) -> float:
        return float(cv2.Laplacian(img.astype(np.float64), cv2.CV_64F).var())

    s = [sharpness(f.image) for f in frames]
    assert s[6] < 0.1 * min(s[5], s[7])
    assert frames[6].image.std() < 0.7 * frames[5].image.std()
    assert frames[6].image.mean() == pytest.approx(frames[5].image.mean(), rel=0.01)
    assert frames[6].truth["defocus"] and not frames[5].truth["defocus"]


def test_bleaching_takes_the_stated_percent_per_minute_of_the_signal():
    frames = list(SyntheticSource(_cfg(motion="still", bleach_per_min=5.0, n_frames=10), interval_s=20.0))
    signal = np.array([f.image.astype(np.float64).mean() - BACKGROUND_COUNTS for f in frames])
    minutes = np.arange(10) * 20.0 / 60.0
    np.testing.assert_allclose(signal / signal[0], 0.95**minutes, rtol=2e-4)
    assert signal[0] > 0.1 * SIGNAL_COUNTS


def test_stage_drift_is_rigid_and_in_the_truth():
    cam = SyntheticCamera(_cfg(motion="still", drift_px_per_frame=(0.5, -0.25), n_frames=9))
    t = cam.truth(5)
    np.testing.assert_allclose(t["u_px"], 0.5, atol=1e-5)
    np.testing.assert_allclose(t["v_px"], -0.25, atol=1e-5)
    win = cv2.createHanningWindow((128, 96), cv2.CV_64F)
    (dx, dy), _ = cv2.phaseCorrelate(cam.clean(0).astype(np.float64), cam.clean(8).astype(np.float64), win)
    assert (dx, dy) == pytest.approx((4.0, -2.0), abs=0.15)


@pytest.mark.parametrize("texture", ["blobs", "particles", "filaments", "photo"])
def test_textures_have_contrast_everywhere_and_follow_the_truth(texture):
    cam = SyntheticCamera(_cfg(motion="free", texture=texture, strain_rate_per_frame=0.04))
    img = cam.clean(0)
    assert -0.02 <= img.min() and img.max() <= 1.02  # cubic sampling overshoots a little
    tiles = img[: 96 // 32 * 32, :].reshape(3, 32, 4, 32).std(axis=(1, 3))
    assert tiles.min() > 0.02, tiles  # structure in every 32 px tile: PIV can lock on
    assert _warp_error(cam, 2) < 0.01
    again = SyntheticCamera(_cfg(motion="free", texture=texture, strain_rate_per_frame=0.04))
    assert np.array_equal(again.clean(0), img)


def test_bad_artefact_frames_name_the_key():
    with pytest.raises(ValueError, match=r"flash_frames=\[12\] outside the run: give frame indices 0..11"):
        _cfg(flash_frames=[3, 12])


def test_recording_is_a_two_channel_imagej_hyperstack_with_its_truth(tmp_path):
    cfg = _cfg(motion="pinned-detach", channels=2, uncaging_frame=2, detach_frame=6, flash_frames=[2],
               n_frames=8, noise_rel=0.02)
    path = tmp_path / "rec.tif"
    write_recording(path, cfg, interval_s=20.0)
    with tifffile.TiffFile(path) as tif:
        assert tif.is_imagej and tif.series[0].axes == "TCYX" and tif.series[0].shape == (8, 2, 96, 128)
        assert tif.imagej_metadata["finterval"] == 20.0
        data = tif.asarray()
    cam = SyntheticCamera(cfg, interval_s=20.0)
    assert np.array_equal(data[5, 0], cam.image(5)[0]) and np.array_equal(data[5, 1], cam.uncaging_image(5))
    truth = json.loads(truth_path(path).read_text())
    assert truth["truth_meta"]["detach_frame"] == 6 and truth["truth_meta"]["uncaging_frame"] == 2
    assert truth["detached"] == [i >= 6 for i in range(8)] and truth["flash"][2] is True
    with pytest.raises(OutputExistsError, match=r"rec\.tif exists"):
        write_recording(path, cfg)
