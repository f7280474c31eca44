"""OnlineAnalysis: the per-pair metrics chain, its options, events and extremes."""

import numpy as np
import pytest

from gelstream.analysis.online import METRIC_NAMES, OnlineAnalysis
from gelstream.analysis.vectorfield import VectorField
from gelstream.errors import ConfigError
from gelstream.tests.gel_images import WALLS, render, slab
from gelstream.tests.strain_truth import CASES, affine_field, green_lagrange

CONTRACT = ("hencky_areal", "hencky_areal_cum", "hencky_paper", "hencky_paper_cum", "boundary_hencky_cum",
            "q_abs", "cos2theta", "kurtosis", "activity", "valid_fraction")


def test_contract_metric_names_are_all_returned():
    assert set(CONTRACT) <= set(METRIC_NAMES)
    oa = OnlineAnalysis(interval_s=1.0)
    up = oa.update(affine_field(CASES["uniaxial"]), None, index=1, time_s=0.0)
    assert set(up.metrics) == set(METRIC_NAMES)
    assert {"exx", "eyy", "exy", "hencky_areal", "hencky_areal_cum_field"} <= set(up.maps)
    assert "gel_mask" not in up.maps  # no image
    assert up.maps["exx"].dtype == np.float32 and up.maps["exx"].shape == (24, 24)


def test_exact_isotropic_contraction_run():
    F = CASES["isotropic"]
    oa = OnlineAnalysis(interval_s=2.0, events=("stall_end",))
    n = 15
    for i in range(1, n + 1):
        up = oa.update(affine_field(F, n=32), None, index=i, time_s=2.0 * i)
    m = up.metrics
    E = green_lagrange(F)
    assert m["hencky_areal_cum"] == pytest.approx(n * np.log(0.99), rel=0.02)
    assert m["hencky_paper"] == pytest.approx(0.5 * np.log(1 + E[0, 0] + E[1, 1]), rel=1e-5)
    assert m["hencky_paper_cum"] == pytest.approx(n * m["hencky_paper"], rel=1e-5)
    assert np.isnan(m["q_abs"]) and m["n_no_direction"] == 32 * 32  # isotropic: no direction
    assert m["valid_fraction"] == 1.0 and m["n_invalid_j"] == 0
    assert np.isfinite(m["activity"]) and m["activity"] > 0


def test_exact_uniaxial_gives_q_one_and_rotation_zero_strain():
    oa = OnlineAnalysis(interval_s=1.0)
    for i in range(1, 6):
        m = oa.update(affine_field(CASES["uniaxial"]), None, index=i, time_s=float(i)).metrics
    assert m["q_abs"] == pytest.approx(1.0) and m["cos2theta"] == pytest.approx(1.0)
    rot = OnlineAnalysis(interval_s=1.0)
    for i in range(1, 6):
        m = rot.update(affine_field(CASES["rotation"]), None, index=i, time_s=float(i)).metrics
    assert abs(m["hencky_areal_cum"]) < 1e-6 and abs(m["hencky_paper_cum"]) < 1e-6
    assert np.isnan(m["q_abs"])


def test_switched_off_metrics_are_nan_and_not_computed():
    oa = OnlineAnalysis(interval_s=1.0, order=False, intermittency=False, boundary_strain=False)
    assert oa._corr is None and not oa._segment
    up = oa.update(affine_field(CASES["uniaxial"]), render(slab()), index=1, time_s=0.0)
    for k in ("q_abs", "cos2theta", "kurtosis", "boundary_hencky_cum"):
        assert np.isnan(up.metrics[k])
    assert "gel_mask" not in up.maps
    assert oa.correlation() is None


def test_a_single_frame_and_finish():
    oa = OnlineAnalysis(interval_s=1.0, events=("stall_end",))
    up = oa.update(affine_field(CASES["uniaxial"]), None, index=1, time_s=0.0)
    assert np.isnan(up.metrics["kurtosis"]) and up.events == []
    assert oa.finish() == []
    s = oa.summary()
    assert s["t_relax"] == pytest.approx(2.5 / (1 - 10))


def test_all_nan_fields_are_survived():
    f = affine_field(np.eye(2))
    nanf = VectorField(x=f.x, y=f.y, u=np.full(f.shape, np.nan, np.float32), v=np.full(f.shape, np.nan, np.float32),
                       valid=np.zeros(f.shape, bool), quality=np.full(f.shape, np.nan, np.float32))
    oa = OnlineAnalysis(interval_s=1.0, events=("stall_end",))
    for i in range(1, 4):
        m = oa.update(nanf, None, index=i, time_s=float(i)).metrics
    assert np.isnan(m["hencky_areal"]) and np.isnan(m["q_abs"]) and np.isnan(m["kurtosis"])
    assert m["hencky_areal_cum"] == 0.0 and m["valid_fraction"] == 0.0
    assert m["n_no_gradient"] == f.u.size


def test_det_f_nonpositive_run_counts_invalid():
    oa = OnlineAnalysis(interval_s=1.0)
    m = oa.update(affine_field(np.diag([-0.5, 1.0])), None, index=1, time_s=0.0).metrics
    assert m["n_invalid_j"] == 24 * 24 and np.isnan(m["hencky_areal"])


def test_stall_end_fires_once_after_the_pre_uncaging_baseline():
    rng = np.random.default_rng(0)
    oa = OnlineAnalysis(interval_s=1.0, uncaging_time_s=10.0, events=("stall_end",), stall_m_frames=3)
    events, phases = [], []
    for i in range(1, 60):
        t = i - 10.0
        s = 1.0 if t < 20 else 0.995
        f = affine_field(np.diag([s, s]), n=16, noise_px=0.002, rng=rng)
        up = oa.update(f, None, index=i, time_s=t)
        events += up.events
        phases.append(up.metrics["phase"])
    assert [e.kind for e in events] == ["stall_end"]
    assert 20 <= events[0].time_s <= 23
    assert phases[0] == 0 and phases[-1] == 1
    s = oa.summary()
    assert 20 <= s["stall_time_s"] <= 23


def test_pinned_run_with_images_detects_detachment_and_boundary_strain():
    oa = OnlineAnalysis(interval_s=5.0, boundary="pinned", walls_px=WALLS, events=("detachment", "hourglass"))
    f = affine_field(np.eye(2), n=15, spacing=16.0)
    shapes = [slab()] * 5 + [slab(x1=170)] * 3
    events = []
    for i, sh in enumerate(shapes, start=1):
        up = oa.update(f, render(sh, seed=i), index=i, time_s=5.0 * i)
        events += up.events
        assert up.maps["gel_mask"].shape == (256, 256) and up.maps["gel_mask"].dtype == np.uint8
    assert [e.kind for e in events] == ["detachment"] and events[0].frame == 6
    a0, a1 = slab().sum(), slab(x1=170).sum()
    assert up.metrics["boundary_hencky_cum"] == pytest.approx(0.5 * np.log(a1 / a0), abs=0.02)
    assert up.metrics["gel_area_um2"] == pytest.approx(a1, rel=0.05)


@pytest.mark.parametrize("edge", ["half_step", "threshold"])
def test_the_boundary_strain_is_measured_at_the_chosen_edge_and_the_detectors_see_the_threshold_mask(edge):
    from gelstream.analysis.segmentation import segment_gel

    oa = OnlineAnalysis(interval_s=5.0, boundary="pinned", walls_px=WALLS, events=("detachment",),
                        segmentation_edge=edge)
    f = affine_field(np.eye(2), n=15, spacing=16.0)
    frames = [render(slab(), seed=1), render(slab(y0=80, y1=176), seed=2)]
    for i, im in enumerate(frames):  # the first pair's area is the reference
        up = oa.update(f, im, index=i + 1, time_s=5.0 * (i + 1))
    a0, a1 = (segment_gel(im, walls_px=WALLS, edge=edge).area_px for im in frames)
    assert up.metrics["boundary_hencky_cum"] == pytest.approx(0.5 * np.log(a1 / a0), rel=1e-9)
    assert np.array_equal(up.maps["gel_mask"].astype(bool), segment_gel(frames[1], walls_px=WALLS).upsampled(
        (256, 256)).astype(bool))


def test_free_scene_runs_no_wall_detector():
    oa = OnlineAnalysis(interval_s=1.0, boundary="free", events=("local_rupture", "global_rupture"))
    assert oa.walls_px is None and not any(e in oa._pathways.enabled for e in ("detachment", "hourglass"))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"interval_s": 0.0}, "interval_s"),
        ({"interval_s": 1.0, "boundary": "glued"}, "boundary"),
        ({"interval_s": 1.0, "boundary": "pinned"}, "walls_px"),
        ({"interval_s": 1.0, "boundary": "pinned", "walls_px": (200.0, 100.0)}, "walls_px"),
        ({"interval_s": 1.0, "events": ("detachment",)}, "free scene"),
        ({"interval_s": 1.0, "walls_px": (10.0, 100.0)}, "walls_px"),
        ({"interval_s": 1.0, "events": ("explosion",)}, "events"),
        ({"interval_s": 1.0, "strain_fit_k": 4}, "strain_fit_k"),
        ({"interval_s": 1.0, "j_min": 1.5}, "j_min"),
        ({"interval_s": 1.0, "history_frames": 1}, "history_frames"),
        ({"interval_s": 1.0, "stall_k_sd": 0.0}, "stall_k_sd"),
    ],
)
def test_bad_options_are_rejected_with_their_name(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        OnlineAnalysis(**{**kwargs, "events": kwargs.get("events", ("stall_end",))})


def test_unknown_options_are_rejected():
    with pytest.raises(TypeError, match="strain_fit_kk"):
        OnlineAnalysis(interval_s=1.0, strain_fit_kk=3)


def test_zero_displacement_gives_zero_strain_and_nan_order_and_kurtosis():
    oa = OnlineAnalysis(interval_s=1.0, events=("stall_end",))
    for i in range(1, 5):
        m = oa.update(affine_field(np.eye(2)), None, index=i, time_s=float(i)).metrics
    assert m["hencky_areal"] == 0.0 and m["hencky_areal_cum"] == 0.0 and m["hencky_paper_cum"] == 0.0
    assert np.isnan(m["q_abs"]) and np.isnan(m["kurtosis"])  # no direction; zero-variance rows
    assert m["activity"] == 0.0


def test_warped_images_through_piv_and_the_whole_chain():
    # tolerant: the PIV engine is being upgraded concurrently (see tests/test_strain.py)
    from gelstream.analysis.piv import piv
    from gelstream.tests.strain_truth import warped_sequence

    F = np.diag([0.99, 0.99])
    frames = warped_sequence(F, 6, size=384, seed=2)
    oa = OnlineAnalysis(interval_s=1.0, boundary_strain=False)
    for i in range(1, 6):
        m = oa.update(piv(frames[i - 1], frames[i], preset="balanced"), frames[i], index=i, time_s=float(i)).metrics
    assert m["hencky_areal_cum"] == pytest.approx(5 * np.log(0.99), rel=0.02)
    # nematic_order of PIV noise sits at its floor; the paper's q_abs (4 theta_p) sees the grid's 4-fold
    # preference of noise directions (docs/numerics.md, order metrics) and reads higher
    assert m["nematic_order"] < 3 * m["nematic_order_noise_floor"]


def test_a_degenerate_one_row_grid_gives_nan_metrics_not_an_error():
    f = VectorField(x=np.arange(5, dtype=np.float32) * 16, y=np.zeros(1, np.float32), u=np.zeros((1, 5), np.float32),
                    v=np.zeros((1, 5), np.float32), valid=np.ones((1, 5), bool), quality=np.ones((1, 5), np.float32))
    oa = OnlineAnalysis(interval_s=1.0)
    m = oa.update(f, None, index=1, time_s=0.0).metrics
    assert np.isnan(m["hencky_areal"]) and m["hencky_areal_cum"] == 0.0 and np.isnan(m["q_abs"])


def test_detachment_from_the_flow_is_reported_once():
    rng = np.random.default_rng(0)
    walls = (8.0, 376.0)  # the 24 x 16 px grid spans 8 ... 376
    oa = OnlineAnalysis(interval_s=2.0, boundary="pinned", walls_px=walls, events=("detachment", "stall_end"))
    events = []
    for i in range(1, 25):
        s = 1.0 if i < 15 else 0.99
        up = oa.update(affine_field(np.diag([s, s]), noise_px=0.01, rng=rng), None, index=i, time_s=2.0 * i)
        events += up.events
    det = [e for e in events if e.kind == "detachment"]
    assert len(det) == 1 and det[0].frame == 15 and "wall=both" in det[0].detail and det[0].emitted_frame == 15
    s = oa.summary()
    # steady contraction after the event: activity grows to the last frame, so there is no decay after
    # its peak to fit (NaN), while the pinned part before it has a rate
    assert np.isfinite(s["decay_rate_before_per_s"]) and np.isnan(s["decay_rate_after_per_s"])


def _spot_field(n, amp, rng, noise_px, spacing=16.0):
    # a radial inflow towards an off-centre spot: heterogeneous contraction (strain varies in space)
    x = (np.arange(n) * spacing + spacing / 2).astype(np.float32)
    gx, gy = np.meshgrid(x.astype(np.float64), x.astype(np.float64))
    cx, cy, w = 0.3 * n * spacing, 0.6 * n * spacing, 0.2 * n * spacing
    g = np.exp(-((gx - cx) ** 2 + (gy - cy) ** 2) / (2 * w * w))
    u = -amp * (gx - cx) * g + rng.normal(0, noise_px, g.shape)
    v = -amp * (gy - cy) * g + rng.normal(0, noise_px, g.shape)
    return VectorField(x=x, y=x.copy(), u=u.astype(np.float32), v=v.astype(np.float32),
                       valid=np.ones(g.shape, bool), quality=np.ones(g.shape, np.float32))


def test_kurtosis_is_on_the_accumulated_field_and_noise_rows_are_nan_and_counted():
    rng = np.random.default_rng(7)
    # pure noise (no motion): the accumulated field is a random walk of noise -> every row below the SNR guard
    oa = OnlineAnalysis(interval_s=1.0, boundary_strain=False)
    ks = [oa.update(_spot_field(24, 0.0, rng, 0.05), None, index=i, time_s=float(i)).metrics["kurtosis"]
          for i in range(1, 21)]
    assert np.isnan(ks).all() and oa.summary()["n_low_snr_rows"] == 20
    # the same without the guard: noise alone drives the causal-row kurtosis up with the row length
    raw = OnlineAnalysis(interval_s=1.0, boundary_strain=False, intermittency_field="step", intermittency_snr_min=0)
    kr = [raw.update(_spot_field(24, 0.0, rng, 0.05), None, index=i, time_s=float(i)).metrics["kurtosis"]
          for i in range(1, 21)]
    assert kr[-1] > 8 and kr[-1] > 2 * kr[4]
    # a heterogeneous contraction well above the noise: rows exist, kurtosis of a smooth history stays low
    sp = OnlineAnalysis(interval_s=1.0, boundary_strain=False)
    kk = [sp.update(_spot_field(24, 0.01, rng, 0.02), None, index=i, time_s=float(i)).metrics["kurtosis"]
          for i in range(1, 21)]
    assert np.isfinite(kk[2:]).all() and sp.summary()["n_low_snr_rows"] == 0
    C = sp.offline_arrays()["correlation_matrix"]
    assert C.shape == (20, 20) and np.nanmin(C) > 0.95  # one pattern growing: configurations stay correlated
    with pytest.raises(ConfigError, match="intermittency_field"):
        OnlineAnalysis(interval_s=1.0, intermittency_field="cum")


def test_set_uncaging_gives_the_detectors_their_baseline_and_emits_a_passed_stall_end():
    from gelstream.tests.strain_truth import affine_field

    rng = np.random.default_rng(4)
    oa = OnlineAnalysis(interval_s=1.0, events=("stall_end",), boundary_strain=False, order=False,
                        intermittency=False)
    events = []
    for i in range(1, 20):  # provisional times (since frame 0); the gel contracts from frame 8 on
        s = 1.0 if i < 8 else 0.995
        up = oa.update(affine_field(np.diag([s, s]), noise_px=0.005, rng=rng), None, index=i, time_s=float(i))
        events += up.events
    assert events == [] and oa.summary()["stall_reason_code"] == 1  # no pre-uncaging frames known yet
    oa.set_uncaging(6, 6.0)  # found at the arrival of frame 20: uncaging at frame 6
    up = oa.update(affine_field(np.diag([0.995, 0.995]), noise_px=0.005, rng=rng), None, index=20, time_s=14.0)
    (ev,) = [e for e in up.events if e.kind == "stall_end"]
    assert ev.frame == 8 and ev.emitted_frame == 20 and ev.time_s == pytest.approx(2.0)
    assert oa.summary()["stall_time_s"] == pytest.approx(2.0)


def _gel_field(mask: np.ndarray, F: np.ndarray, *, window_px: float = 32.0, edge_gain: float = 0.5) -> VectorField:
    """An exact affine field on the gel; windows that straddle its edge read ``edge_gain`` of it, background 0."""
    from dataclasses import replace

    from scipy import ndimage

    f = affine_field(F, n=15, spacing=16.0, center=128.0)
    r, c = np.meshgrid(f.y.astype(int), f.x.astype(int), indexing="ij")
    inside = mask[r, c]
    whole = ndimage.minimum_filter(mask.astype(np.uint8), size=int(window_px) + 1, mode="constant", cval=1) > 0
    gain = np.where(inside, np.where(whole[r, c], 1.0, edge_gain), 0.0)
    return replace(f, u=(gain * f.u).astype(np.float32), v=(gain * f.v).astype(np.float32),
                   settings={"engine": "piv", "window_px": window_px, "step_px": 16.0})


def test_windows_straddling_the_gel_edge_are_left_out_of_the_strain():
    # a window across the gel's edge reads only its material part (here half the motion): every node whose
    # window or fit stencil reaches such a window is dropped, so the finite gel's mean is the exact value
    F = np.diag([0.99, 0.99])
    fld = _gel_field(slab(), F)
    assert (~np.isclose(fld.u, affine_field(F, n=15, spacing=16.0, center=128.0).u) & (fld.u != 0)).sum() > 20
    oa = OnlineAnalysis(interval_s=1.0)
    oa.observe_frame(render(slab(), seed=1), index=0)
    for i in (1, 2):
        m = oa.update(fld, render(slab(), seed=1 + i), index=i, time_s=float(i)).metrics
        assert m["hencky_areal"] == pytest.approx(np.log(0.99), rel=1e-4)
    assert m["hencky_areal_cum"] == pytest.approx(2 * np.log(0.99), rel=2e-3)


def test_a_gel_across_the_frame_keeps_its_frame_edge_nodes():
    # the frame's edge is not the gel's: windows there lie in the gel (PIV keeps them inside the frame)
    mask = slab(x0=0, x1=256)
    oa = OnlineAnalysis(interval_s=1.0)
    oa.observe_frame(render(mask, seed=1), index=0)
    m = oa.update(_gel_field(mask, np.diag([0.99, 0.99])), render(mask, seed=2), index=1, time_s=1.0).metrics
    assert m["hencky_areal"] == pytest.approx(np.log(0.99), rel=1e-4)
    used = oa.offline_arrays()["correlation_mask"].astype(bool)
    assert used[:, 0].any() and used[:, -1].any() and used.sum() >= 2 * 15


def test_a_gel_narrower_than_a_window_keeps_its_nodes_and_warns_once(caplog):
    mask = slab(y0=118, y1=142)  # 24 px tall: no node has its 32-px window and its stencil inside
    oa = OnlineAnalysis(interval_s=1.0)
    oa.observe_frame(render(mask, seed=1), index=0)
    with caplog.at_level("WARNING", logger="gelstream.analysis.online"):
        for i in (1, 2, 3):
            m = oa.update(_gel_field(mask, np.diag([0.99, 0.99])), render(mask, seed=1 + i), index=i,
                          time_s=float(i)).metrics
    assert np.isfinite(m["hencky_areal"]) and np.isfinite(m["hencky_areal_cum"])
    assert m["hencky_areal"] < 0  # the edge windows' contraction, under-read
    warned = [r for r in caplog.records if "PIV window" in r.getMessage()]
    assert len(warned) == 2 and all("larger field of view" in r.getMessage() for r in warned)  # nodes, points


def test_a_field_without_its_window_uses_the_configured_one():
    # a field replayed from run.h5 carries no settings: the run's window, given to the analysis, is used
    mask, F = slab(), np.diag([0.99, 0.99])
    bare = _gel_field(mask, F)
    bare = VectorField(x=bare.x, y=bare.y, u=bare.u, v=bare.v, valid=bare.valid, quality=bare.quality)
    for window, exact in ((32.0, True), (None, False)):
        oa = OnlineAnalysis(interval_s=1.0, piv_window_px=window)
        oa.observe_frame(render(mask, seed=1), index=0)
        m = oa.update(bare, render(mask, seed=2), index=1, time_s=1.0).metrics
        assert bool(m["hencky_areal"] == pytest.approx(np.log(0.99), rel=1e-4)) is exact
    with pytest.raises(ConfigError, match="piv_window_px"):
        OnlineAnalysis(interval_s=1.0, piv_window_px=0.0)
