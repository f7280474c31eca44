"""Gel segmentation (scikit-image): known shapes, walls, blank/constant/NaN frames; boundary strain."""

import numpy as np
import pytest

from gelstream.analysis.boundary_strain import BoundaryStrain, cumulative, hencky_step, paper_step
from gelstream.analysis.segmentation import block_mean, segment_gel
from gelstream.errors import InputError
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
