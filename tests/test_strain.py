"""Strain: plane-fit gradients, Green-Lagrange and Hencky strains, accumulation (exact fields and warped images)."""

import itertools

import numpy as np
import pytest

from gelstream.analysis.accumulate import LagrangianAccumulator, PaperAccumulator, bilinear_nan, fixed_grid_cumulative
from gelstream.analysis.gradients import plane_fit_gradients
from gelstream.analysis.order import nematic_order
from gelstream.analysis.strain import hencky_areal_mean, hencky_paper_mean, nanmean_or_nan, strain_field
from gelstream.analysis.vectorfield import VectorField
from gelstream.errors import ConfigError, InputError
from gelstream.tests.strain_truth import CASES, affine_field, green_lagrange, swirl_truth, warped_sequence

# ---------------------------------------------------------------- gradients


def test_plane_fit_matches_lstsq_on_windows_with_nans():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(12, 15))
    f[rng.random(f.shape) < 0.2] = np.nan
    dx, dy = 16.0, 12.0
    for k in (3, 5):
        (g,) = plane_fit_gradients(f, dx=dx, dy=dy, k=k, min_count=3)
        h = k // 2
        for i, j in [(0, 0), (5, 7), (11, 14), (3, 0), (6, 9), (11, 2)]:
            rows, cols, vals = [], [], []
            for di in range(-h, h + 1):
                for dj in range(-h, h + 1):
                    ii, jj = i + di, j + dj
                    if 0 <= ii < f.shape[0] and 0 <= jj < f.shape[1] and np.isfinite(f[ii, jj]):
                        rows.append(di * dy)
                        cols.append(dj * dx)
                        vals.append(f[ii, jj])
            if len(vals) < 3:
                assert np.isnan(g.dfdx[i, j])
                continue
            A = np.column_stack([np.ones(len(vals)), cols, rows])
            coef, *_ = np.linalg.lstsq(A, np.array(vals), rcond=None)
            assert g.count[i, j] == len(vals)
            np.testing.assert_allclose([g.dfdx[i, j], g.dfdy[i, j]], coef[1:], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("k", [3, 5, 7])
def test_plane_fit_exact_on_a_plane_everywhere(k):
    y, x = np.mgrid[0:20, 0:25].astype(float)
    f = 0.3 + 0.02 * x * 8 - 0.05 * y * 8
    (g,) = plane_fit_gradients(f, dx=8.0, dy=8.0, k=k)
    np.testing.assert_allclose(g.dfdx, 0.02, atol=1e-12)
    np.testing.assert_allclose(g.dfdy, -0.05, atol=1e-12)


def test_plane_fit_min_count_and_collinear_give_nan():
    f = np.full((5, 5), np.nan)
    f[2, :] = np.arange(5.0)  # one row only: collinear neighbours
    (g,) = plane_fit_gradients(f, dx=1.0, dy=1.0, k=3, min_count=3)
    assert np.isnan(g.dfdx).all()
    f2 = np.arange(25.0).reshape(5, 5)
    f2[1:4, 1:4] = np.nan
    f2[2, 2] = 1.0
    (g2,) = plane_fit_gradients(f2, dx=1.0, dy=1.0, k=3, min_count=4)
    assert np.isnan(g2.dfdx[2, 2])  # only the centre is finite in its 3x3


@pytest.mark.parametrize("k", [2, 4, 1])
def test_even_or_small_k_is_rejected(k):
    with pytest.raises(ConfigError, match="strain_fit_k"):
        plane_fit_gradients(np.zeros((4, 4)), dx=1.0, dy=1.0, k=k)


# ---------------------------------------------------------------- exact affine fields


@pytest.mark.parametrize("name", list(CASES))
def test_exact_affine_strains(name):
    F = CASES[name]
    st = strain_field(affine_field(F), k=3)
    E = green_lagrange(F)
    np.testing.assert_allclose(st.exx, E[0, 0], atol=2e-7)
    np.testing.assert_allclose(st.eyy, E[1, 1], atol=2e-7)
    np.testing.assert_allclose(st.exy, E[0, 1], atol=2e-7)
    h_true = 0.5 * np.log(np.linalg.det(F))
    np.testing.assert_allclose(st.hencky_areal, h_true, atol=2e-7)
    np.testing.assert_allclose(st.hencky_paper, 0.5 * np.log(1 + E[0, 0] + E[1, 1]), atol=2e-7)
    assert st.n_no_gradient == st.n_invalid_j == 0


def test_paper_formula_flaws_are_what_the_design_says():
    # pure shear 0.3: the paper's formula reports dilation; uniaxial 0.3: half the areal strain
    lam = np.exp(0.3)
    ps = strain_field(affine_field(np.diag([lam, 1 / lam])))
    assert nanmean_or_nan(ps.hencky_areal) == pytest.approx(0.0, abs=1e-6)
    E = green_lagrange(np.diag([lam, 1 / lam]))
    assert nanmean_or_nan(ps.hencky_paper) == pytest.approx(0.5 * np.log(1 + E[0, 0] + E[1, 1]), rel=1e-5)
    assert nanmean_or_nan(ps.hencky_paper) > 0.02


def test_rotation_has_zero_strain_and_no_direction():
    st = strain_field(affine_field(CASES["rotation"]))
    for a in (st.exx, st.eyy, st.exy, st.hencky_areal, st.hencky_paper):
        np.testing.assert_allclose(a, 0.0, atol=1e-6)
    o = nematic_order(st.exx, st.eyy, st.exy, anisotropy_floor=1e-4)
    assert np.isnan(o.q_abs) and o.n_directed == 0 and o.n_no_direction == st.exx.size


def test_det_f_nonpositive_is_invalid_and_counted():
    fold = strain_field(affine_field(np.diag([-0.5, 1.0])))
    assert np.isnan(fold.hencky_areal).all()
    assert fold.n_invalid_j == fold.exx.size
    assert np.isnan(hencky_areal_mean(affine_field(np.diag([-0.5, 1.0]))))
    small = strain_field(affine_field(np.diag([0.04, 1.0])), j_min=0.05)
    assert small.n_invalid_j == small.exx.size
    ok = strain_field(affine_field(np.diag([0.06, 1.0])), j_min=0.05)
    assert ok.n_invalid_j == 0


def test_all_nan_field_gives_nan_and_counts():
    f = affine_field(np.eye(2))
    nanf = VectorField(x=f.x, y=f.y, u=np.full(f.shape, np.nan, np.float32), v=np.full(f.shape, np.nan, np.float32),
                       valid=np.zeros(f.shape, bool), quality=np.full(f.shape, np.nan, np.float32))
    st = strain_field(nanf)
    assert st.n_no_gradient == nanf.u.size
    assert np.isnan(hencky_areal_mean(nanf)) and np.isnan(hencky_paper_mean(nanf))


def test_single_row_grid_gives_nan():
    f = VectorField(x=np.arange(5, dtype=np.float32), y=np.zeros(1, np.float32), u=np.zeros((1, 5), np.float32),
                    v=np.zeros((1, 5), np.float32), valid=np.ones((1, 5), bool), quality=np.ones((1, 5), np.float32))
    assert np.isnan(hencky_areal_mean(f))


def test_jm1_is_accurate_for_tiny_strains():
    e = 1e-7
    st = strain_field(affine_field(np.diag([1 + e, 1 + e]), n=8, spacing=1e4))
    np.testing.assert_allclose(st.hencky_areal, np.log1p(e), rtol=2e-2)


# ---------------------------------------------------------------- accumulation


@pytest.mark.parametrize("name", list(CASES))
def test_lagrangian_accumulation_of_exact_steps(name):
    F = CASES[name]
    acc, paper = LagrangianAccumulator(), PaperAccumulator()
    n = 20
    for _ in range(n):
        f = affine_field(F, n=32)
        st = strain_field(f)
        acc.add(f, st)
        paper.add(nanmean_or_nan(st.hencky_paper))
    truth = n * 0.5 * np.log(np.linalg.det(F))
    assert acc.mean_cum == pytest.approx(truth, rel=0.02, abs=1e-6)
    E = green_lagrange(F)
    assert paper.total == pytest.approx(n * 0.5 * np.log(1 + E[0, 0] + E[1, 1]), rel=1e-4, abs=1e-6)
    # composed F of the surviving points is F^n
    Fn = np.linalg.matrix_power(F, n)
    alive = acc.alive
    np.testing.assert_allclose(acc.F[0][alive], Fn[0, 0], atol=1e-5)
    np.testing.assert_allclose(acc.F[1][alive], Fn[0, 1], atol=1e-5)
    np.testing.assert_allclose(acc.F[3][alive], Fn[1, 1], atol=1e-5)
    np.testing.assert_allclose(acc.cum_field[np.isfinite(acc.cum_field)], truth, atol=1e-5)


def test_lagrangian_beats_fixed_grid_on_rotating_heterogeneous_flow():
    fields, truth, (gx, gy, c) = swirl_truth(48, 8.0, 60)
    inner = np.hypot(gx - c, gy - c) < 0.35 * 48 * 8.0
    acc = LagrangianAccumulator()
    strains = []
    for f in fields:
        st = strain_field(f)
        strains.append(st)
        acc.add(f, st)
    lag = acc.cum_field
    fixed = fixed_grid_cumulative(strains)
    err_lag = np.sqrt(np.nanmean((lag - truth)[inner] ** 2))
    err_fix = np.sqrt(np.nanmean((fixed - truth)[inner] ** 2))
    assert err_lag * 5 < err_fix
    assert np.nanmean(lag[inner]) == pytest.approx(np.mean(truth[inner]), rel=0.02)


def test_accumulation_without_composed_f_gives_the_same_strain():
    a, b = LagrangianAccumulator(), LagrangianAccumulator(compose_f=False)
    fields, _, _ = swirl_truth(24, 8.0, 10)
    for f in fields:
        st = strain_field(f)
        a.add(f, st)
        b.add(f, st)
    np.testing.assert_array_equal(a.cum_field, b.cum_field)
    assert a.mean_cum == b.mean_cum
    with pytest.raises(ConfigError, match="compose_f"):
        b.green_lagrange()
    exx, _, _ = a.green_lagrange()
    assert exx.shape == (24, 24)


def test_bilinear_nan_ignores_nan_corners_and_outside():
    x = np.array([0.0, 1.0, 2.0])
    f = np.array([[0.0, 1.0, 2.0], [10.0, np.nan, 12.0], [20.0, 21.0, 22.0]])
    (v,) = bilinear_nan([f], x, x, np.array([0.5, 0.0, -0.1, 2.0]), np.array([0.0, 0.5, 0.0, 2.0]))
    np.testing.assert_allclose(v[:2], [0.5, 5.0])
    assert np.isnan(v[2]) and v[3] == 22.0


def test_accumulator_rejects_a_changed_grid():
    acc = LagrangianAccumulator()
    f = affine_field(np.eye(2), n=8)
    acc.add(f, strain_field(f))
    g = affine_field(np.eye(2), n=9)
    with pytest.raises(InputError, match="grid"):
        acc.add(g, strain_field(g))


def test_accumulation_survives_all_nan_steps():
    acc = LagrangianAccumulator()
    f = affine_field(CASES["isotropic"], n=16)
    acc.add(f, strain_field(f))
    nanf = VectorField(x=f.x, y=f.y, u=np.full(f.shape, np.nan, np.float32), v=np.full(f.shape, np.nan, np.float32),
                       valid=np.zeros(f.shape, bool), quality=np.full(f.shape, np.nan, np.float32))
    before = acc.mean_cum
    assert acc.add(nanf, strain_field(nanf)) == before
    assert acc.n_lost == f.u.size and np.isnan(acc.cum_field).all()


# ---------------------------------------------------------------- through images warped by F (uses the PIV engine)

IMAGE_CASES = {
    "isotropic": np.diag([0.99, 0.99]),
    "uniaxial": np.diag([0.99, 1.0]),
    "pure_shear": np.diag([1.01, 1 / 1.01]),
    "simple_shear": np.array([[1.0, 0.01], [0.0, 1.0]]),
    "rotation": CASES["rotation"],
}


@pytest.fixture(scope="module")
def piv_fn():
    from gelstream.analysis.piv import piv

    return piv


@pytest.mark.parametrize("name", list(IMAGE_CASES))
def test_warped_images_through_piv(name, piv_fn):
    # Tolerant by design: the PIV engine is being upgraded concurrently; at 1%/frame the balanced
    # preset was within 1% of the truth over 5 steps at 384 px when this was written (single 256 px
    # steps were up to 4% off, and 2-3%/frame strains are underestimated by ~5%).
    F = IMAGE_CASES[name]
    n_steps = 5
    frames = warped_sequence(F, n_steps + 1, size=384)
    acc, paper = LagrangianAccumulator(), PaperAccumulator()
    q = []
    for a, b in itertools.pairwise(frames):
        f = piv_fn(a, b, preset="balanced")
        st = strain_field(f)
        acc.add(f, st)
        paper.add(nanmean_or_nan(st.hencky_paper))
        q.append(nematic_order(st.exx, st.eyy, st.exy, anisotropy_floor=1e-4))
    h_step = 0.5 * np.log(np.linalg.det(F))
    E = green_lagrange(F)
    p_step = 0.5 * np.log(1 + E[0, 0] + E[1, 1])
    scale = 0.01 * n_steps  # strain magnitude of the sequence
    if abs(h_step) > 0:  # area changes: within 2% of 0.5 ln J (measured: 0.05% with the engine of 22:05 UTC)
        assert acc.mean_cum == pytest.approx(n_steps * h_step, rel=0.02)
        assert paper.total == pytest.approx(n_steps * p_step, rel=0.02)
    else:
        # J = 1 (shears, rotation): within 3% of the strain magnitude. Measured with the engine of 22:05 UTC:
        # a systematic -2e-4 per 1% step for pure shear and -1.5e-4 per 1 degree for rotation (a PIV bias,
        # seed-independent; the earlier single-pass engine read +5e-5), so 5 steps read about -1.1e-3.
        assert acc.mean_cum == pytest.approx(0.0, abs=0.03 * scale)
        # the paper formula's own shear signal (+1e-4 per step here) is below that bias and the PIV noise
        assert paper.total == pytest.approx(n_steps * p_step, abs=0.04 * scale)
    if name in ("uniaxial", "pure_shear", "simple_shear"):
        assert min(o.q_abs for o in q) > 0.95
    if name in ("isotropic", "rotation"):
        # no true direction: what remains is PIV noise, at the |Q| noise floor
        for o in q:
            assert o.nematic_order < 3 * o.noise_floor
        # the paper's q_abs (it doubles 2 theta_p again) reads the square grid's 4-fold preference of
        # noise directions, above the floor (docs/numerics.md, order metrics): measured 0.10-0.63 per step
        assert max(o.q_abs for o in q) > 3 * q[0].noise_floor
