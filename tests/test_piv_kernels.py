"""Every numba kernel of analysis/kernels.py (PIV and synthetic images) against its plain-numpy reference."""

import os

import numpy as np
import pytest

from gelstream.analysis import kernels


def test_splat_matches_reference_and_conserves_brightness():
    rng = np.random.default_rng(1)
    x = rng.uniform(-5, 45, 300)
    y = rng.uniform(-5, 35, 300)
    amp = rng.uniform(0.5, 2.0, 300)
    got = kernels.synth_splat_gaussians((30, 40), x, y, amp, 1.1)
    ref = kernels.synth_splat_gaussians_reference((30, 40), x, y, amp, 1.1)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
    inner = (x > 6) & (x < 33) & (y > 6) & (y < 23)
    only_inner = kernels.synth_splat_gaussians((30, 40), x[inner], y[inner], amp[inner], 1.1)
    assert only_inner.sum() == pytest.approx(amp[inner].sum(), rel=1e-3)  # flux conserved (3.5 sigma cut)


def test_zncc_matches_reference_including_windows_that_leave_the_frame():
    rng = np.random.default_rng(2)
    a = rng.random((64, 80), dtype=np.float32)
    b = np.roll(a, (2, -3), axis=(0, 1))
    y0 = np.array([0, 16, 32, 40, 5])
    x0 = np.array([0, 16, 40, 60, 7])
    dy = np.array([2, 2, 2, 30, -9])
    dx = np.array([-3, -3, -3, 0, -3])
    got = kernels.piv_window_zncc(a, b, y0, x0, dy, dx, 16)
    ref = kernels.piv_window_zncc_reference(a, b, y0, x0, dy, dx, 16)
    np.testing.assert_allclose(got, ref, rtol=1e-5, equal_nan=True)
    assert np.isnan(got[3])  # shifted window more than half outside b
    assert np.isfinite(got[4])  # partly outside: its inside part counts
    assert got[1] == pytest.approx(1.0, abs=1e-5)  # the true displacement matches exactly


def test_zncc_of_a_constant_window_is_nan():
    a = np.ones((32, 32), np.float32)
    out = kernels.piv_window_zncc(a, a, np.array([0]), np.array([0]), np.array([0]), np.array([0]), 16)
    assert np.isnan(out[0])


def test_fill_invalid_matches_reference():
    rng = np.random.default_rng(3)
    u = rng.normal(size=(9, 11)).astype(np.float32)
    v = rng.normal(size=(9, 11)).astype(np.float32)
    known = rng.random((9, 11)) > 0.6
    fillable = np.ones((9, 11), bool)
    fillable[0, :3] = False
    gu, gv = kernels.piv_fill_invalid(u, v, known, fillable)
    ru, rv = kernels.piv_fill_invalid_reference(u, v, known, fillable)
    np.testing.assert_allclose(gu, ru, rtol=1e-6, equal_nan=True)
    np.testing.assert_allclose(gv, rv, rtol=1e-6, equal_nan=True)
    assert np.array_equal(gu[known], u[known])  # known vectors untouched
    unknown_blocked = ~known & ~fillable
    assert np.isnan(gu[unknown_blocked]).all()


def test_fill_invalid_reproduces_a_linear_field_in_the_interior():
    _, xx = np.mgrid[0:12, 0:12].astype(np.float32)
    u = 0.1 * xx
    known = np.ones((12, 12), bool)
    known[5, 6] = False  # one hole: the mean of its 8 neighbours of a linear field is exact
    gu, _ = kernels.piv_fill_invalid(u, u, known, np.ones_like(known))
    assert gu[5, 6] == pytest.approx(u[5, 6], abs=1e-6)


@pytest.mark.parametrize("bspline", [False, True])
def test_warp_matches_reference(bspline):
    rng = np.random.default_rng(4)
    img = rng.random((50, 70), dtype=np.float32)
    gu = rng.uniform(-3, 3, (5, 6))
    gv = rng.uniform(-3, 3, (5, 6))
    kw = dict(x0=-4.0, y0=3.0, step_x=14.0, step_y=11.0, bspline=bspline, fill=0.25)
    got = kernels.piv_warp_cubic(img, gu, gv, **kw)
    ref = kernels.piv_warp_cubic_reference(img, gu, gv, **kw)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5)
    assert (got == np.float32(0.25)).any()  # some samples leave the frame and get the fill value


def test_catmull_rom_warp_reproduces_a_ramp_exactly():
    x = np.tile(np.arange(64, dtype=np.float32), (64, 1))
    out = kernels.piv_warp_cubic(x, np.full((3, 3), 0.3), np.zeros((3, 3)), x0=0, y0=0, step_x=30, step_y=30)
    np.testing.assert_allclose(out[5:-5, 5:-5], x[5:-5, 5:-5] + 0.3, atol=1e-4)



def test_warm_up_loads_every_kernel_with_the_types_piv_uses():
    from gelstream.analysis import warm_up

    assert warm_up() >= 0.0
    for fn in (kernels._piv_warp, kernels._piv_zncc, kernels._piv_fill, kernels._synth_splat,
               kernels._piv_structure_blocks, kernels._piv_laplace_diff, kernels._piv_block_moments,
               kernels._piv_cross_spectrum, kernels._piv_peak_neighbourhood, kernels._piv_neighbour_median,
               kernels._piv_centred_windows):
        assert fn.signatures, fn  # loaded (from the cache or compiled): a stage's first pair pays nothing
    a = np.random.default_rng(0).random((96, 96)).astype(np.float32)
    n_sigs = {fn: len(fn.signatures) for fn in (kernels._piv_warp, kernels._piv_zncc, kernels._piv_fill,
                                                kernels._piv_structure_blocks, kernels._piv_laplace_diff,
                                                kernels._piv_block_moments, kernels._piv_cross_spectrum,
                                                kernels._piv_peak_neighbourhood, kernels._piv_neighbour_median,
                                                kernels._piv_centred_windows)}
    from gelstream.analysis import piv

    piv(a, np.roll(a, 1, axis=1), preset="fast")
    piv(a, np.roll(a, 1, axis=1), preset="balanced")
    assert {fn: len(fn.signatures) for fn in n_sigs} == n_sigs  # no new specialisation was needed


def test_importing_a_light_analysis_module_does_not_load_the_piv_engine():
    import subprocess
    import sys

    code = ("import sys, gelstream.analysis.events, gelstream.analysis.strain; "
            "print(int(any(m in sys.modules for m in ('numba', 'scipy.fft', 'cv2'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "0"  # the source stage imports these: it needs no numba, FFT or OpenCV
    from gelstream.analysis import PRESETS, piv  # and the public names still load on first use

    assert callable(piv) and "balanced" in PRESETS


@pytest.mark.parametrize(("shape", "r0", "c0", "nb", "step"),
                         [((64, 80), 0, 0, (4, 5), 8), ((67, 53), 1, 2, (3, 2), 9)])
def test_structure_blocks_match_reference_including_the_mirrored_edges(shape, r0, c0, nb, step):
    img = np.random.default_rng(5).random(shape, dtype=np.float32) * 200
    got = kernels.piv_structure_blocks(img, r0, c0, nb[0], nb[1], step)
    ref = kernels.piv_structure_blocks_reference(img, r0, c0, nb[0], nb[1], step)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-3)


def test_structure_blocks_of_a_ramp_are_its_gradient_squared():
    yy, xx = np.mgrid[0:40, 0:40].astype(np.float32)
    got = kernels.piv_structure_blocks(3 * xx - 2 * yy, 1, 1, 2, 2, 8)  # samples inside the frame only
    np.testing.assert_allclose(got[0], 9 * 64)
    np.testing.assert_allclose(got[1], 4 * 64)
    np.testing.assert_allclose(got[2], -6 * 64)


@pytest.mark.parametrize(("shape", "stride"), [((50, 70), 1), ((61, 47), 6)])
def test_laplace_diff_matches_reference(shape, stride):
    img = np.random.default_rng(6).random(shape, dtype=np.float32) * 100
    got = kernels.piv_laplace_diff(img, stride)
    ref = kernels.piv_laplace_diff_reference(img, stride)
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-3)


def test_block_moments_match_reference():
    img = (np.random.default_rng(7).random((45, 52), dtype=np.float32) * 300).astype(np.float32)
    got, x = kernels.piv_block_moments(img, 150.0, 3, 2, 4, 5, 8)
    ref, x_ref = kernels.piv_block_moments_reference(img, 150.0, 3, 2, 4, 5, 8)
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-3)
    np.testing.assert_array_equal(x, x_ref)
    assert x.shape == (32, 40)


def test_centred_windows_match_reference_at_shifted_corners_and_a_large_offset():
    rng = np.random.default_rng(9)
    img = (rng.random((50, 61)) * 200 + 30000).astype(np.float32)
    r0 = np.array([[0, 3, 18], [10, 34, 2]])
    c0 = np.array([[0, 45, 7], [29, 1, 45]])
    got, e = kernels.piv_centred_windows(img, r0, c0, 16)
    ref, e_ref = kernels.piv_centred_windows_reference(img, r0, c0, 16)
    assert got.shape == (2, 3, 16, 16)
    np.testing.assert_allclose(got, ref, atol=2e-3)  # float32 of values ~30000: a few ulps
    np.testing.assert_allclose(e, e_ref, rtol=1e-4)
    np.testing.assert_allclose(got.mean(axis=(-2, -1)), 0.0, atol=2e-3)
    np.testing.assert_allclose(got[1, 2] + img[2:18, 45:61].mean(dtype=np.float64), img[2:18, 45:61], rtol=1e-6)


def test_centred_windows_refuse_a_window_outside_the_image():
    img = np.zeros((20, 20), np.float32)
    with pytest.raises(ValueError, match="inside"):
        kernels.piv_centred_windows(img, np.array([[5]]), np.array([[6]]), 16)


@pytest.mark.parametrize("half_shift", [False, True])
def test_cross_spectrum_matches_reference(half_shift):
    rng = np.random.default_rng(8)
    fa, fb = ((rng.normal(size=(6, 8, 5)) + 1j * rng.normal(size=(6, 8, 5))).astype(np.complex64) for _ in range(2))
    ref = kernels.piv_cross_spectrum_reference(fb, fa, half_shift)
    got = kernels.piv_cross_spectrum(fb, fa, half_shift)
    assert got is fb
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)


def test_peaks_match_reference_including_wrapped_neighbourhoods_and_nan():
    rng = np.random.default_rng(9)
    corr = rng.random((50, 16, 16), dtype=np.float32)
    corr[0, 0, 15] = 5.0  # peak in a corner: its neighbourhoods wrap around
    corr[1, 7, 0] = 5.0
    corr[2, 3, 4] = np.nan
    got = kernels.piv_peaks(corr.copy(), 2)
    ref = kernels.piv_peaks_reference(corr.copy(), 2)
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_array_equal(g, r)
    assert (got[0][0], got[1][0]) == (0, 15)


@pytest.mark.parametrize("shape", [(1, 1), (1, 5), (2, 7), (3, 3), (9, 12)])
def test_neighbour_median_matches_reference_with_holes_and_edges(shape):
    rng = np.random.default_rng(10)
    f = rng.normal(size=shape).astype(np.float32)
    f[rng.random(shape) < 0.3] = np.nan
    got = kernels.piv_neighbour_median(f)
    ref = kernels.piv_neighbour_median_reference(f)
    for g, r in zip(got, ref, strict=True):
        np.testing.assert_allclose(g, r, rtol=1e-6, atol=1e-7, equal_nan=True)


@pytest.mark.skipif(kernels.numba.config.NUMBA_NUM_THREADS < 2, reason="needs two kernel threads")
@pytest.mark.skipif(os.environ.get("OMP_WAIT_POLICY", "").upper() != "PASSIVE",
                    reason="the user chose another OpenMP wait policy (kept)")
def test_kernel_threads_do_not_spin_between_kernels():
    # OpenMP's default lets the idle worker spin (~ms) after every parallel kernel: CPU burnt that scipy.fft's
    # threads need (130 against 82 ms of CPU per 2048² fast pair). Short gaps between kernels show it.
    import time

    img = np.random.default_rng(0).random((256, 256)).astype(np.float32)
    with kernels.kernel_threads(2):
        kernels.piv_block_moments(img, 0.5, 0, 0, 16, 16, 16)
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(50):
            kernels.piv_block_moments(img, 0.5, 0, 0, 16, 16, 16)
            time.sleep(0.002)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    assert cpu < 0.15 * wall, (cpu, wall)  # spinning: 0.28 at load 8, ~1 (a whole core) on a quiet machine
