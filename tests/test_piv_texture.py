"""Which windows the images allow to correlate (analysis/piv_texture.py), and the seed trigger built on it."""

import cv2
import numpy as np

from gelstream.analysis import piv
from gelstream.analysis import synthetic_images as si
from gelstream.analysis.piv_correlation import extract_windows, make_grid, window_means
from gelstream.analysis.piv_texture import (
    correlatable_windows,
    failed_regions,
    noise_sigma,
    structure_in_noise_units,
)


def test_noise_sigma_recovers_the_added_noise_under_a_texture():
    rng = np.random.default_rng(0)
    tex = 50 * cv2.GaussianBlur(rng.random((300, 400)).astype(np.float32), (0, 0), 1.5)
    for sigma in (0.5, 2.0, 5.0):
        img = (100 + tex + rng.normal(0, sigma, tex.shape)).astype(np.float32)
        assert abs(noise_sigma(img) / sigma - 1) < 0.1, sigma


def test_window_means_by_blocks_and_by_summed_area_equal_the_direct_mean():
    img = np.random.default_rng(1).random((203, 150)).astype(np.float32)
    for window, step in ((32, 16), (32, 8), (24, 10)):  # the last: step does not divide the window
        grid = make_grid(img.shape, window, step)
        direct = extract_windows(img, grid).mean(axis=(-2, -1), dtype=np.float64)
        np.testing.assert_allclose(window_means(img, grid), direct, rtol=1e-5)


def test_structure_is_about_one_for_noise_and_large_for_particles_small_for_a_stripe():
    rng = np.random.default_rng(2)
    grid = make_grid((256, 256), 32, 16)
    noise = rng.normal(10, 1.0, (256, 256)).astype(np.float32)
    q_noise = structure_in_noise_units(noise, grid)
    assert 0.5 < np.median(q_noise) < 1.5
    p = si.particle_pair((256, 256), si.zero_field(), seed=3).frame_a
    assert np.min(structure_in_noise_units(p, grid)) > 5
    stripes = np.tile(100 * np.sin(np.arange(256) / 3.0), (256, 1)).astype(np.float32)  # varies along x only
    stripes += rng.normal(0, 1.0, stripes.shape).astype(np.float32)
    assert np.max(structure_in_noise_units(stripes, grid)) < 2  # one-dimensional: no 2-D structure


def test_correlatable_windows_are_the_seeded_half_only():
    n = 256
    p = si.particle_pair((n, n), si.uniform_field(1.3, 0.4), seed=5)
    rng = np.random.default_rng(6)
    a, b = p.frame_a.copy(), p.frame_b.copy()
    a[:, n // 2 :] = rng.normal(0.1, 0.02, (n, n // 2))  # unseeded right half: camera noise only
    b[:, n // 2 :] = rng.normal(0.1, 0.02, (n, n // 2))
    grid = make_grid((n, n), 32, 16)
    ok = correlatable_windows(a, b, grid)
    x = grid.x
    assert ok[:, x + 16 <= n // 2].all()
    assert not ok[:, x - 16 >= n // 2].any()


def test_failed_regions_drop_isolated_failures():
    valid = np.ones((10, 10), bool)
    valid[2, 2] = False  # isolated
    valid[6:9, 5:9] = False  # a region
    f = failed_regions(valid, np.ones_like(valid))
    assert not f[2, 2]
    assert f[7, 6:8].all()


def test_balanced_runs_no_seed_for_an_unseeded_region():
    n = 384
    p = si.particle_pair((n, n), si.uniform_field(1.3, 0.4), seed=5)
    rng = np.random.default_rng(7)
    a, b = p.frame_a.copy(), p.frame_b.copy()
    a[:, 2 * n // 3 :] = rng.normal(0.1, 0.02, (n, n - 2 * n // 3))
    b[:, 2 * n // 3 :] = rng.normal(0.1, 0.02, (n, n - 2 * n // 3))
    r = piv(a, b, preset="balanced")
    assert 1 - r.valid_fraction > 0.2  # the unseeded third fails...
    assert "seeded_by" not in r.settings and "seed_skipped" in r.settings  # ...and costs no seed
    seeded = r.x + 16 < 2 * n // 3
    tu, tv = p.truth(r.x, r.y)
    ok = r.valid & seeded[None, :]
    assert ok[:, seeded].mean() > 0.95
    assert np.sqrt(np.mean((r.u - tu)[ok] ** 2 + (r.v - tv)[ok] ** 2) / 2) < 0.03


def test_balanced_runs_no_seed_for_a_decorrelated_patch_in_small_motion():
    n = 384
    p = si.particle_pair((n, n), si.uniform_field(1.3, 0.4), seed=8)
    other = si.particle_pair((n, n), si.zero_field(), seed=9)
    b = p.frame_b.copy()
    b[96:288, 96:288] = other.frame_b[96:288, 96:288]  # new particles: textured, but nothing to match
    r = piv(p.frame_a, b, preset="balanced")
    assert r.settings.get("seed_failed_share", 0) > 0.02
    assert "seeded_by" not in r.settings, r.settings
    assert r.settings["seed_skipped"].startswith("failed regions bordered")


def test_balanced_follows_a_contraction_beyond_its_first_window():
    """a = 0.08: two passes alone fail; the refinement passes converge on it. a = 0.12: the DIS seed runs."""
    n = 768
    c = (n - 1) / 2
    p = si.particle_pair((n, n), si.contraction_field(0.08, c, c), seed=10)
    plain = piv(p.frame_a, p.frame_b, preset="balanced", seed="none", refine_passes=0)
    r = piv(p.frame_a, p.frame_b, preset="balanced")
    assert plain.valid_fraction < 0.9
    assert r.valid_fraction > 0.99 and len(r.settings["corrections_px"]) > 1
    tu, tv = p.truth(r.x, r.y)
    assert np.sqrt(np.mean((r.u - tu)[r.valid] ** 2 + (r.v - tv)[r.valid] ** 2) / 2) < 0.05
    p = si.particle_pair((n, n), si.contraction_field(0.12, c, c), seed=10)
    r = piv(p.frame_a, p.frame_b, preset="balanced")
    assert r.settings.get("seeded_by") == "dis" and r.valid_fraction > 0.95
    tu, tv = p.truth(r.x, r.y)
    assert np.sqrt(np.mean((r.u - tu)[r.valid] ** 2 + (r.v - tv)[r.valid] ** 2) / 2) < 0.05
