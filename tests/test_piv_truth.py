"""PIV presets and optical-flow engines against exactly known displacement fields (synthetic images)."""

import numpy as np
import pytest

from gelstream.analysis import VectorField, piv
from gelstream.analysis import synthetic_images as si

N = 320
FIELDS = {
    "uniform": si.uniform_field(2.3, -1.6),
    "contraction_0.01": si.contraction_field(0.01, N / 2, N / 2),
    "contraction_0.05": si.contraction_field(0.05, N / 2 + 7, N / 2 - 5),
    "rotation": si.rotation_field(np.deg2rad(1.5), N / 2, N / 2),
    "zero": si.zero_field(),
}
ENGINES = [("fast", "piv"), ("balanced", "piv"), ("accurate", "piv"), ("balanced", "dis"), ("balanced", "farneback")]
# RMS bound (px) on valid vectors, per (preset, engine); measured errors are ~2x below these
RMS_BOUND = {
    ("fast", "piv"): 0.15,
    ("balanced", "piv"): 0.03,
    ("accurate", "piv"): 0.03,
    ("balanced", "dis"): 0.08,
    ("balanced", "farneback"): 0.08,
}
_PAIRS: dict = {}


def pair(texture: str, field: str) -> si.SyntheticPair:
    key = (texture, field)
    if key not in _PAIRS:
        make = si.particle_pair if texture == "particles" else si.filament_pair
        _PAIRS[key] = make((N, N), FIELDS[field], seed=11)
    return _PAIRS[key]


def errors(r: VectorField, p: si.SyntheticPair) -> tuple[float, float, np.ndarray]:
    tu, tv = p.truth(r.x, r.y)
    eu, ev = (r.u - tu)[r.valid], (r.v - tv)[r.valid]
    return float(np.sqrt(np.mean(eu**2 + ev**2) / 2)), float(max(abs(eu.mean()), abs(ev.mean()))), np.hypot(eu, ev)


@pytest.mark.parametrize("texture", ["particles", "filaments"])
@pytest.mark.parametrize("field", list(FIELDS))
@pytest.mark.parametrize(("preset", "engine"), ENGINES)
def test_known_field(preset, engine, field, texture):
    p = pair(texture, field)
    r = piv(p.frame_a, p.frame_b, preset=preset, engine=engine)
    rms, bias, err = errors(r, p)
    if preset == "fast" and field == "contraction_0.05":
        # a single 32 px pass cannot follow a 1.6 px displacement change across its window: those are rejected
        assert (err < 1.0).all()
        return
    bound = RMS_BOUND[(preset, engine)] * (2.0 if texture == "filaments" else 1.0)
    bound *= 2.5 if field == "contraction_0.05" else 1.0  # 5 % strain per frame: 1.6 px across a window
    assert r.valid_fraction > 0.9
    assert rms < bound, (rms, bound)
    assert bias < (bound if engine != "piv" else bound / 2), bias
    assert np.isfinite(r.u).all() and np.isfinite(r.v).all()


def test_vector_field_layout_and_settings():
    p = pair("particles", "uniform")
    r = piv(p.frame_a, p.frame_b, preset="balanced")
    assert r.u.dtype == np.float32 and r.v.dtype == np.float32 and r.valid.dtype == bool
    assert r.x.ndim == 1 and r.y.ndim == 1 and r.u.shape == (len(r.y), len(r.x))
    assert r.settings["preset"] == "balanced" and r.settings["passes_run"] == [64, 32]
    assert "seeded_by" not in r.settings  # seed="auto": not needed here
    assert r.spacing_px == (16.0, 16.0)
    assert np.nanmedian(r.u) == pytest.approx(2.3, abs=0.02)  # +u along columns
    assert np.nanmedian(r.v) == pytest.approx(-1.6, abs=0.02)  # +v along rows
    assert (r.quality[r.valid] > 1.1).all()  # quality is the peak ratio


def test_zero_displacement_is_below_5_millipixels_in_the_mean():
    p = pair("particles", "zero")
    for preset in ("fast", "balanced", "accurate"):
        r = piv(p.frame_a, p.frame_b, preset=preset)
        assert abs(float(r.u[r.valid].mean())) <= 0.005 and abs(float(r.v[r.valid].mean())) <= 0.005


def test_identical_frames_give_exactly_zero():
    p = pair("particles", "uniform")
    r = piv(p.frame_a, p.frame_a, preset="balanced")
    assert r.valid.all()
    assert np.abs(r.u).max() < 1e-4 and np.abs(r.v).max() < 1e-4


def test_predictor_single_pass_matches_multipass():
    p = pair("particles", "contraction_0.01")
    full = piv(p.frame_a, p.frame_b, preset="balanced")
    seeded = piv(p.frame_a, p.frame_b, preset="balanced", predictor=full)
    assert seeded.settings["predictor_used"] and seeded.settings["passes_run"] == [32]
    assert errors(seeded, p)[0] < 0.02
    # without the predictor the same single 32 px pass is much worse
    single = piv(p.frame_a, p.frame_b, preset="balanced", seed="none", windows=(32,))
    assert errors(single, p)[0] > 2 * errors(seeded, p)[0]


def test_predictor_on_another_grid_and_with_nan_is_resampled():
    p = pair("particles", "uniform")
    coarse = piv(p.frame_a, p.frame_b, preset="fast")
    u = coarse.u.copy()
    u[0, 0] = np.nan
    pred = VectorField(coarse.x, coarse.y, u, coarse.v, coarse.valid, coarse.quality, coarse.settings)
    r = piv(p.frame_a, p.frame_b, preset="balanced", predictor=pred)
    assert r.settings["predictor_used"]
    assert errors(r, p)[0] < 0.03


def test_integer_and_float_dtypes_and_non_square_frames():
    p = si.particle_pair((200, 330), si.uniform_field(1.4, 0.6), seed=5, dtype=np.uint16)
    ref = None
    for dt in (np.uint16, np.int32, np.float64, np.float32, np.uint8):
        a = (p.frame_a // 16 if dt is np.uint8 else p.frame_a).astype(dt)
        b = (p.frame_b // 16 if dt is np.uint8 else p.frame_b).astype(dt)
        r = piv(a, b, preset="balanced")
        assert r.u.shape == (11, 19)
        rms = errors(r, si.SyntheticPair(a, b, si.uniform_field(1.4, 0.6), ""))[0]
        assert rms < 0.05, (dt, rms)
        ref = r if ref is None else ref


def test_mask_roi_vectors_outside_are_nan_and_never_replaced():
    p = pair("particles", "uniform")
    mask = np.zeros((N, N), bool)
    mask[:, : N // 2] = True
    r = piv(p.frame_a, p.frame_b, preset="balanced", mask=mask)
    outside = r.x > N / 2 + 16
    assert np.isnan(r.u[:, outside]).all() and not r.valid[:, outside].any()
    inside = r.x < N / 2 - 16
    assert r.valid[:, inside].mean() > 0.95
    assert errors(r, p)[0] < 0.03


def test_balanced_seeds_itself_when_the_multipass_loses_vectors():
    n = 512
    p = si.particle_pair((n, n), si.uniform_field(40.0, -3.0), seed=4)  # beyond half of the 64 px first window
    plain = piv(p.frame_a, p.frame_b, preset="balanced", seed="none")
    r = piv(p.frame_a, p.frame_b, preset="balanced")
    assert plain.valid_fraction < 0.5
    assert r.settings["seeded_by"] == "dis" and r.valid_fraction > 0.9
    assert errors(r, p)[0] < 0.05


def test_balanced_without_its_seed_runs_the_multipass():
    p = pair("particles", "contraction_0.01")
    r = piv(p.frame_a, p.frame_b, preset="balanced", seed="none")
    assert r.settings["passes_run"] == [64, 32] and "seeded_by" not in r.settings
    assert errors(r, p)[0] < 0.02


def test_window_px_override_scales_every_pass():
    p = pair("particles", "uniform")
    r = piv(p.frame_a, p.frame_b, preset="balanced", window_px=48, seed="none")
    assert r.settings["passes_run"] == [96, 48] and r.settings["window_px"] == 48
    assert errors(r, p)[0] < 0.03


@pytest.mark.parametrize("preset", ["fast", "balanced", "accurate"])
def test_a_wrong_predictor_is_rejected_and_the_full_passes_run(preset):
    p = pair("particles", "uniform")
    good = piv(p.frame_a, p.frame_b, preset=preset)
    wrong = VectorField(good.x, good.y, good.u + 20.0, good.v - 20.0, good.valid, good.quality, {})
    r = piv(p.frame_a, p.frame_b, preset=preset, predictor=wrong)
    # fast and balanced (one pass after the predictor) reject it; accurate's three passes recover by themselves
    assert r.settings.get("predictor_rejected", False) == (preset != "accurate")
    assert errors(r, p)[0] < 0.15 and r.valid_fraction > 0.9


@pytest.mark.slow
def test_accurate_follows_a_strong_contraction_at_1024():
    """a = 0.05 at 1024²: 25 px at the edges, 1.6 px across a 32 px window (the DIS seed carries it)."""
    n = 1024
    p = si.particle_pair((n, n), si.contraction_field(0.05, n / 2, n / 2), seed=2)
    r = piv(p.frame_a, p.frame_b, preset="accurate")
    rms, bias, _ = errors(r, p)
    assert r.valid_fraction > 0.98 and rms < 0.02 and bias < 0.005


def test_fast_places_its_windows_from_a_binned_64_px_pass_so_twenty_px_shifts_are_found():
    p = si.particle_pair((N, N), si.uniform_field(20.4, -13.7), seed=12)  # beyond half of a 32 px window
    r = piv(p.frame_a, p.frame_b, preset="fast")
    assert r.settings["passes_run"] == [64, 32] and r.settings["coarse_scale"] == 2
    assert r.valid_fraction > 0.8  # the outer windows lose their content beyond the frame edge
    assert errors(r, p)[0] < 0.1
    single = piv(p.frame_a, p.frame_b, preset="fast", coarse_scale=1, windows=(32, 32))
    assert single.valid_fraction < 0.1  # what the 32 px first window of the old preset found


def test_a_busy_machine_runs_one_thread_and_the_field_does_not_depend_on_it():
    from gelstream.analysis.piv import threads_to_use

    assert threads_to_use(2, load=0.8, cores=2) == 2
    assert threads_to_use(2, load=3.0, cores=2) == 1  # 1.5 runnable tasks per core or more
    assert threads_to_use(1, load=0.0, cores=16) == 1
    pair = si.particle_pair((256, 256), si.uniform_field(1.3, -0.6), seed=3)
    one = piv(pair.frame_a, pair.frame_b, workers=1)
    two = piv(pair.frame_a, pair.frame_b, workers=2)
    np.testing.assert_array_equal(one.u, two.u)
    np.testing.assert_array_equal(one.valid, two.valid)
