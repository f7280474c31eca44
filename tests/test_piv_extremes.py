"""Numerical extremes of the PIV engines: each test states what comes out.

Common rule: never a crash, never NaN spread over the frame, never a wrong vector
marked valid; rejected vectors are flagged (valid=False) and finite where they could
be replaced, NaN where nothing can be measured.
"""

import numpy as np
import pytest

from gelstream.analysis import piv
from gelstream.analysis import synthetic_images as si
from gelstream.errors import ConfigError, InputError

N = 256
ENGINES = [("fast", "piv"), ("balanced", "piv"), ("accurate", "piv"), ("balanced", "dis"), ("balanced", "farneback")]


@pytest.fixture(scope="module")
def shifted():
    return si.particle_pair((N, N), si.uniform_field(1.3, 0.4), seed=3)


@pytest.mark.parametrize(("preset", "engine"), ENGINES)
@pytest.mark.parametrize("kind", ["blank", "constant", "saturated_constant"])
def test_featureless_frames_give_no_valid_vector_and_nan(preset, engine, kind):
    value = {"blank": 0.0, "constant": 7.5, "saturated_constant": 65535}[kind]
    a = np.full((N, N), value, np.uint16 if kind == "saturated_constant" else np.float32)
    r = piv(a, a.copy(), preset=preset, engine=engine)
    assert r.u.size > 0
    assert not r.valid.any()
    assert np.isnan(r.u).all() and np.isnan(r.v).all()  # nothing measured, nothing to replace from


@pytest.mark.parametrize(("preset", "engine"), ENGINES)
def test_clipped_saturated_particles_still_measure_the_shift(shifted, preset, engine):
    a = np.clip(shifted.frame_a * 10, 0, 1)
    b = np.clip(shifted.frame_b * 10, 0, 1)
    r = piv(a, b, preset=preset, engine=engine)
    assert r.valid_fraction > 0.8
    assert np.median(r.u[r.valid]) == pytest.approx(1.3, abs=0.1)
    assert np.median(r.v[r.valid]) == pytest.approx(0.4, abs=0.1)


@pytest.mark.parametrize(("preset", "engine"), ENGINES)
def test_nan_and_inf_pixels_stay_local(shifted, preset, engine):
    a = shifted.frame_a.copy()
    b = shifted.frame_b.copy()
    a[100, 100] = np.nan
    a[200, :] = np.nan  # a whole NaN row
    b[50:60, 50:60] = np.inf
    b[10, 10] = -np.inf
    r = piv(a, b, preset=preset, engine=engine)
    assert np.isfinite(r.u).all() and np.isfinite(r.v).all()
    assert r.valid_fraction > 0.9
    err = np.hypot(r.u - 1.3, r.v - 0.4)[r.valid]
    assert np.median(err) < 0.1


@pytest.mark.parametrize(("preset", "engine"), ENGINES)
def test_all_nan_frame_gives_nan_field(preset, engine):
    a = np.full((N, N), np.nan, np.float32)
    r = piv(a, a, preset=preset, engine=engine)
    assert not r.valid.any() and np.isnan(r.u).all()


@pytest.mark.parametrize(("preset", "engine"), ENGINES)
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("shift", [(40.0, 0.0), (-35.0, 10.0), (20.0, 20.0), (17.0, 0.0), (9.0, 0.0)])
def test_large_displacements_are_right_or_flagged_never_wrapped(preset, engine, seed, shift):
    """Shifts above a quarter (8/16 px) and half (16/32 px) of the first window.

    Whatever is marked valid is right (within 1 px at the frame edge, where content
    leaves the frame, and 0.2 px inside); wrapped peaks are flagged invalid.
    """
    p = si.particle_pair((N, N), si.uniform_field(*shift), seed=seed)
    r = piv(p.frame_a, p.frame_b, preset=preset, engine=engine)
    err = np.hypot(r.u - shift[0], r.v - shift[1])
    assert (err[r.valid] < 1.0).all()
    interior = np.zeros(r.shape, bool)
    interior[2:-2, 2:-2] = True
    assert (err[r.valid & interior] < 0.2).all()
    if preset == "fast" and max(abs(shift[0]), abs(shift[1])) > 32:  # beyond half of its 64 px first window
        assert not r.valid.any()


def test_zero_displacement_noise_only(shifted):
    p = si.particle_pair((N, N), si.zero_field(), seed=8)
    for preset, engine in ENGINES:
        r = piv(p.frame_a, p.frame_b, preset=preset, engine=engine)
        assert abs(float(np.mean(r.u[r.valid]))) <= 0.005, (preset, engine)
        assert abs(float(np.mean(r.v[r.valid]))) <= 0.005, (preset, engine)


@pytest.mark.parametrize(("preset", "engine"), ENGINES)
def test_frame_smaller_than_one_window_gives_an_empty_field(shifted, preset, engine):
    r = piv(shifted.frame_a[:20, :30], shifted.frame_b[:20, :30], preset=preset, engine=engine)
    assert r.shape == (0, 0) and r.u.shape == (0, 0) and r.valid_fraction == 0.0
    assert "smaller" in r.settings["empty_reason"]


@pytest.mark.parametrize(("preset", "engine"), ENGINES)
def test_frame_of_about_one_window_gives_a_one_row_field(shifted, preset, engine):
    r = piv(shifted.frame_a[:40, :70], shifted.frame_b[:40, :70], preset=preset, engine=engine)
    assert r.shape[0] == 1 and r.shape[1] >= 1
    assert np.allclose(r.u[r.valid], 1.3, atol=0.15) and r.valid.any()


@pytest.mark.parametrize(("preset", "engine"), ENGINES)
def test_mask_hiding_everything(shifted, preset, engine):
    r = piv(shifted.frame_a, shifted.frame_b, preset=preset, engine=engine, mask=np.zeros((N, N), bool))
    assert not r.valid.any() and np.isnan(r.u).all() and np.isnan(r.quality).all()


def test_rejected_vectors_are_replaced_finite_and_flagged(shifted):
    a = shifted.frame_a.copy()
    b = shifted.frame_b.copy()
    b[96:160, 96:160] = np.random.default_rng(0).random((64, 64))  # decorrelated patch
    r = piv(a, b, preset="balanced")
    assert (~r.valid).sum() >= 4
    assert np.isfinite(r.u).all()  # replaced
    inside = (r.x > 100) & (r.x < 156)
    rows = (r.y > 100) & (r.y < 156)
    assert not r.valid[np.ix_(rows, inside)].any()
    assert np.allclose(r.u[~r.valid], 1.3, atol=0.3)  # the neighbours' mean


def test_bad_inputs_raise_clear_errors(shifted):
    a = shifted.frame_a
    with pytest.raises(InputError, match="same shape"):
        piv(a, a[:-1])
    with pytest.raises(InputError, match="2-D"):
        piv(a[None], a[None])
    with pytest.raises(InputError, match="mask"):
        piv(a, a, mask=np.ones((3, 3), bool))
    with pytest.raises(InputError, match="dtype"):
        piv(a.astype(complex), a.astype(complex))
    with pytest.raises(ConfigError, match="preset='slow'"):
        piv(a, a, preset="slow")
    with pytest.raises(ConfigError, match=r"unknown PIV option 'windw_px'.*window_px"):
        piv(a, a, windw_px=32)
    with pytest.raises(ConfigError, match="engine"):
        piv(a, a, engine="lk")
    with pytest.raises(ConfigError, match="overlap"):
        piv(a, a, overlap=1.0)
    with pytest.raises(ConfigError, match="subpixel"):
        piv(a, a, subpixel="centroid")
