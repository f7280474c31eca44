"""Gel segmentation (scikit-image): known shapes, walls, blank/constant/NaN frames; boundary strain."""

import numpy as np
import pytest

from gelstream.analysis.boundary_strain import BoundaryStrain, cumulative, hencky_step, paper_step
from gelstream.analysis.segmentation import block_mean, segment_gel
from gelstream.errors import ConfigError, InputError
from gelstream.tests.gel_images import WALLS, render, slab, split, with_hole


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_segments_a_known_slab():
    truth = slab()
    seg = segment_gel(render(truth), walls_px=WALLS)
    assert _iou(seg.mask, truth) > 0.95
    assert seg.area_px == pytest.approx(truth.sum(), rel=0.03)
    assert len(seg.component_areas_px) == 1 and seg.n_holes == 0


def test_restricted_between_the_walls():
    truth = slab()
    seg = segment_gel(render(truth, outside_walls_bright=True), walls_px=WALLS)
    cols = np.flatnonzero(seg.mask.any(axis=0))
    assert cols.min() >= WALLS[0] - 1 and cols.max() <= WALLS[1] + 1
    assert _iou(seg.mask, truth) > 0.9


def test_holes_are_filled_in_the_mask_and_kept_in_raw():
    truth = with_hole()
    seg = segment_gel(render(truth), walls_px=WALLS)
    hole = slab() & ~truth
    assert seg.n_holes == 1
    # smoothing (8 px) and closing (8 px) shrink a hole by about its rim: ~70% of a 50x28 px hole remains
    assert 0.5 * hole.sum() < seg.hole_area_px <= 1.1 * hole.sum()
    assert seg.mask[128, 128] and not seg.raw[128, 128]


def test_split_gel_has_two_large_components_and_largest_is_kept():
    seg = segment_gel(render(split()), walls_px=WALLS)
    assert len(seg.component_areas_px) == 2
    assert seg.area_px == pytest.approx(seg.component_areas_px[0])
    assert seg.pieces.sum() > seg.mask.sum()


def test_downsampled_segmentation_of_a_large_frame():
    big = np.kron(slab(), np.ones((4, 4), bool))
    img = np.kron(render(slab()), np.ones((4, 4), np.uint16))
    seg = segment_gel(img, walls_px=(WALLS[0] * 4, WALLS[1] * 4), max_side_px=256)
    assert seg.factor == 4
    assert seg.area_px == pytest.approx(big.sum(), rel=0.03)
    up = seg.upsampled(img.shape)
    assert up.shape == img.shape and _iou(up, big) > 0.95


@pytest.mark.parametrize("value", [0, 65535, 1000])
def test_blank_saturated_constant_frames_give_an_empty_mask(value):
    seg = segment_gel(np.full((128, 128), value, np.uint16))
    assert seg.area_px == 0 and not seg.mask.any() and seg.component_areas_px == ()


def test_nan_and_inf_pixels_are_survived():
    img = render(slab()).astype(np.float32)
    img[10:20, 40:60] = np.nan
    img[100, 100] = np.inf
    seg = segment_gel(img, walls_px=WALLS)
    assert _iou(seg.mask, slab()) > 0.9
    assert np.isfinite(block_mean(img, 4)).all()


def test_bad_frames_are_rejected():
    with pytest.raises(InputError, match="2-D"):
        segment_gel(np.zeros((3, 4, 5)))


def test_boundary_strain_is_half_log_of_area_ratio():
    areas = np.array([1000.0, 950.0, 900.0, 0.0, 850.0, np.nan, 800.0])
    cum = cumulative(areas)
    assert cum[-1] == pytest.approx(0.5 * np.log(800 / 1000))
    b = BoundaryStrain()
    out = [b.add(a) for a in areas]
    assert out[-1] == pytest.approx(0.5 * np.log(800 / 1000)) and b.n_missing == 2
    # the paper's sqrt form is the first-order version, with our sign (contraction negative)
    assert paper_step(1000, 950) == pytest.approx(np.sqrt(0.95) - 1)
    assert paper_step(1000, 999) == pytest.approx(hencky_step(1000, 999), rel=1e-3)
    assert np.isnan(hencky_step(0, 10)) and np.isnan(hencky_step(10, np.nan))
    assert cumulative(areas, form="paper")[2] == pytest.approx((np.sqrt(950) - np.sqrt(1000)) / np.sqrt(1000)
                                                               + (np.sqrt(900) - np.sqrt(950)) / np.sqrt(950))


def test_pure_noise_frame_has_no_gel():
    seg = segment_gel(render(np.zeros_like(slab()), seed=4))
    assert seg.area_px == 0


def _textured(mask, level, *, seed=0, bg=0.1, noise=0.02):
    """uint16 frame: a textured gel of brightness ``level`` (scalar or per pixel) where ``mask``."""
    import cv2

    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.random(mask.shape).astype(np.float32), (0, 0), 1.5)
    tex = (tex - tex.min()) / np.ptp(tex)
    img = bg + mask * level * (0.5 + 0.5 * tex) + rng.normal(0, noise, mask.shape)
    return np.clip(img * 4000, 0, 65535).astype(np.uint16)


def _edges(mask, x0, x1, y0, y1, inset=20):
    """Mean left, right and top edge of a segmented box, px off the true x0, x1, y0 (rows/columns away from corners)."""
    rows, cols = mask[y0 + inset:y1 - inset], mask[:, x0 + inset:x1 - inset].T
    return (np.mean([np.flatnonzero(r)[0] for r in rows]) - x0, np.mean([np.flatnonzero(r)[-1] + 1 for r in rows]) - x1,
            np.mean([np.flatnonzero(c)[0] for c in cols]) - y0)


def test_the_half_step_edge_is_at_the_gel_edge_however_bright_the_gel():
    y, x = np.mgrid[0:192, 0:192]
    box = (x >= 40) & (x < 152) & (y >= 50) & (y < 142)
    for level in (0.2, 0.6):
        half = _edges(segment_gel(_textured(box, level), edge="half_step").mask, 40, 152, 50, 142)
        thr = _edges(segment_gel(_textured(box, level), edge="threshold").mask, 40, 152, 50, 142)
        assert np.abs(half).max() < 0.5, (level, half)  # the smoothing (8 px) does not move it
        assert np.abs(thr).max() > 0.5  # the threshold's edge sits ~1 px out on this gel


def test_a_gel_brighter_on_one_side_keeps_its_bright_edge_with_the_half_step():
    # a gel 4x brighter at its right edge than at its left (denser where it contracted): a threshold set by
    # the whole frame puts the bright edge ~4 px out; the local half step within ~1.5 px
    y, x = np.mgrid[0:192, 0:192].astype(float)
    box = (x >= 40) & (x < 152) & (y >= 50) & (y < 142)
    level = 0.2 * (1 + 3 * (x - 40) / 112)
    for seed in (0, 1):
        img = _textured(box, level, seed=seed)
        right_half = _edges(segment_gel(img, edge="half_step").mask, 40, 152, 50, 142)[1]
        right_thr = _edges(segment_gel(img, edge="threshold").mask, 40, 152, 50, 142)[1]
        assert abs(right_half) < 2.0 and right_thr > 3.0, (right_half, right_thr)


def test_the_threshold_mask_can_carry_the_half_step_area():
    y, x = np.mgrid[0:192, 0:192].astype(float)
    box = (x >= 40) & (x < 152) & (y >= 50) & (y < 142)
    img = _textured(box, 0.2 * (1 + 3 * (x - 40) / 112), seed=2)
    both = segment_gel(img, half_step_area=True)
    assert np.array_equal(both.mask, segment_gel(img).mask)  # what the detectors read is unchanged
    assert both.half_step_area_px == segment_gel(img, edge="half_step").area_px
    assert np.isnan(segment_gel(img).half_step_area_px)


def test_an_unknown_edge_locator_is_refused_by_name():
    with pytest.raises(ConfigError, match="edge"):
        segment_gel(render(slab()), edge="midpoint")
