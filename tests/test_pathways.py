"""Relaxation pathways from masks: detachment, hourglass, local and global rupture, each once, on time."""

import numpy as np
import pytest

from gelstream.analysis.pathways import MASK_EVENTS, PathwayDetector, WallDetachmentDetector
from gelstream.analysis.segmentation import segment_gel
from gelstream.errors import ConfigError
from gelstream.tests.gel_images import WALLS, hourglass, render, slab, split, with_hole


def _run(shapes, enabled=MASK_EVENTS, walls=WALLS):
    det = PathwayDetector(enabled=tuple(enabled), walls_px=walls)
    events = []
    for i, m in enumerate(shapes):
        seg = segment_gel(render(m, seed=i), walls_px=walls)
        events += det.update(seg, index=i, time_s=10.0 * i)
    return events


BASE = [slab()] * 4


@pytest.mark.parametrize(
    ("kind", "shape"),
    [
        ("hourglass", hourglass()),
        ("local_rupture", with_hole()),
        ("global_rupture", split()),
    ],
)
def test_each_pathway_fires_once_at_its_first_frame(kind, shape):
    events = _run([*BASE, shape, shape, shape])
    kinds = [e.kind for e in events]
    assert kinds == [kind], kinds
    e = events[0]
    assert e.frame == 4 and e.time_s == 40.0 and 0.5 <= e.confidence <= 1.0


def test_a_steady_gel_fires_nothing():
    assert _run([slab()] * 8) == []


def test_a_one_frame_blip_does_not_fire():
    assert _run([*BASE, with_hole(), slab(), slab()]) == []


def test_empty_and_bad_frames_are_no_evidence():
    blank = np.zeros_like(slab())
    assert _run([*BASE, blank, blank, blank]) == []  # two frames without a gel fired detachment at 1.0 before
    det = PathwayDetector(enabled=MASK_EVENTS, walls_px=WALLS)
    events = []
    for i, m in enumerate([*BASE, with_hole(), with_hole(), slab()]):
        events += det.update(segment_gel(render(m, seed=i), walls_px=WALLS), index=i, time_s=i, bad=i in (4, 5))
    assert events == []
    # a bad frame inside a run neither extends nor breaks it: the hole at 4 and 6 (5 bad) is a run of 2
    det = PathwayDetector(enabled=MASK_EVENTS, walls_px=WALLS)
    events = []
    for i, m in enumerate([*BASE, with_hole(), slab(), with_hole()]):
        events += det.update(segment_gel(render(m, seed=i), walls_px=WALLS), index=i, time_s=i, bad=i == 5)
    assert [(e.kind, e.frame) for e in events] == [("local_rupture", 4)]


def test_wall_events_need_walls():
    with pytest.raises(ConfigError, match="walls_px"):
        PathwayDetector(enabled=("hourglass",), walls_px=None)
    with pytest.raises(ConfigError, match="events"):
        PathwayDetector(enabled=("stall_end",), walls_px=WALLS)


# --- detachment from the flow and the masks --------------------------------------------------------
GRID = (np.arange(20) * 16.0 + 8.0).astype(np.float32)  # 20 x 20 nodes, 8 ... 312 px
WALLS_F = (8.0, 312.0)


def _field(i, *, detach_at=None, wall="both", rate=0.004, along=0.02, drift=(0.0, 0.0), noise=0.02, rng=None):
    """A pinned gel contracting along the walls (v only), letting go of ``wall`` at ``detach_at``.

    While pinned, u = 0 at every node and v = -along (Y - centre): motion along the walls only. Once
    detached, the gel contracts in x towards the wall that holds (or the centre): u = -rate (X - x_hold).
    The stage drift is added to every node.
    """
    gx, gy = np.meshgrid(GRID.astype(np.float64), GRID.astype(np.float64))
    u = np.zeros_like(gx)
    v = -along * (gy - gy.mean())
    if detach_at is not None and i >= detach_at:
        hold = {"both": gx.mean(), "left": WALLS_F[1], "right": WALLS_F[0]}[wall]
        u = -rate * (gx - hold)
    u = u + drift[0] + rng.normal(0, noise, u.shape)
    v = v + drift[1] + rng.normal(0, noise, v.shape)
    return u, v


def _detect(n=40, pre=5, bad=(), **kw):
    rng = np.random.default_rng(kw.pop("seed", 0))
    det = WallDetachmentDetector(walls_px=WALLS_F)
    events = []
    for i in range(1, n):
        u, _ = _field(i, rng=rng, **kw)
        ev = det.update(GRID, GRID, u, np.ones(u.shape, bool), None, index=i, time_s=float(i - pre),
                        pair_bad=i in bad)
        events += [(e, i) for e in ev]
    return events, det


@pytest.mark.parametrize("drift", [(0.0, 0.0), (0.5, -0.3), (-0.5, 0.5)])
def test_motion_along_the_walls_and_drift_are_not_detachment(drift):
    # strong contraction along the walls (v up to 3 px/frame at the top and bottom) and 0.5 px/frame of drift
    events, det = _detect(n=60, along=0.02, drift=drift)
    assert events == []
    assert det.drift_px == pytest.approx(drift[0], abs=0.02)


@pytest.mark.parametrize(("wall", "drift"), [("both", 0.0), ("left", 0.4), ("right", -0.4), ("left", -0.5)])
def test_detachment_from_one_or_both_walls_at_the_true_frame(wall, drift):
    events, _ = _detect(detach_at=20, wall=wall, drift=(drift, 0.2))
    assert len(events) == 1
    ev, at = events[0]
    assert ev.kind == "detachment" and ev.frame == 20 and at == 20  # many times the threshold: at once
    assert f"wall={wall}" in ev.detail
    assert 0.5 <= ev.confidence <= 1.0


def test_a_slow_detachment_is_found_and_bad_pairs_are_skipped():
    # 0.0015 /frame: the free edge moves 0.45 px/frame; a flash spoils pairs 20 and 21
    events, _ = _detect(detach_at=20, wall="left", rate=0.0015, bad=(20, 21))
    (ev, at), = events
    assert ev.frame == 22 and at == 22 and "wall=left" in ev.detail
    # 0.15 px/frame of span, 10 noise SDs (reference 0.08 px/frame = 5.3 SDs): one pair is short of the
    # CUSUM threshold, a second confirms it
    events, _ = _detect(detach_at=20, wall="both", rate=0.0006, noise=0.005)
    (ev, at), = events
    assert ev.frame == 20 and at == 21 and ev.confidence < 0.9
    # one huge bad pair before (a flash, or a defocused frame's garbage field) is no evidence
    rng = np.random.default_rng(3)
    det = WallDetachmentDetector(walls_px=WALLS_F)
    for i in range(1, 30):
        u, _ = _field(i, rng=rng)
        if i in (10, 11):
            u = u + np.where(GRID < 160, 3.0, -3.0)[None, :]
        assert det.update(GRID, GRID, u, None, None, index=i, time_s=i - 5.0, pair_bad=i in (10, 11)) == []


def test_detachment_from_the_masks_follows_the_drift():
    from gelstream.tests.gel_images import SIZE

    det = WallDetachmentDetector(walls_px=WALLS)
    x = (np.arange(16) * 16.0 + 8).astype(np.float32)
    zero = np.zeros((16, 16))
    events = []
    # the stage drifts by +0.5 px/frame: the flow says so, the walls move with it, the gel stays on them
    for i in range(1, 30):
        shift = 0.5 * i
        gel = slab(x0=WALLS[0] + shift, x1=min(WALLS[1] + shift, SIZE - 1))
        seg = segment_gel(render(gel, seed=i), walls_px=det.walls_now())  # as OnlineAnalysis does
        events += det.update(x, x, zero + 0.5, None, seg, index=i, time_s=i - 3.0)
    assert events == [] and det.shift_px == pytest.approx(0.5 * 29, abs=0.5)
    # no flow signal (e.g. a textureless gel), but the right edge leaves its wall by 40 px at frame 10
    det = WallDetachmentDetector(walls_px=WALLS)
    events = []
    for i in range(1, 16):
        gel = slab(x1=WALLS[1] - (40 if i >= 10 else 0))
        seg = segment_gel(render(gel, seed=i), walls_px=WALLS)
        events += det.update(x, x, zero, np.zeros((16, 16), bool), seg, index=i, time_s=i - 3.0)
    assert [e.frame for e in events] == [10] and "wall=right" in events[0].detail


def test_a_detachment_whose_speed_builds_up_is_found_within_two_frames():
    # the edge speed grows as 1 - exp(-(i - 19) / 2): 0.39, 0.63, 0.78, ... of 0.3 px/frame at the free edge
    rng = np.random.default_rng(5)
    det = WallDetachmentDetector(walls_px=WALLS_F)
    events = []
    for i in range(1, 40):
        u, _ = _field(i, rng=rng, noise=0.05, drift=(0.3, -0.2))
        if i >= 20:
            u = u - 0.001 * (1 - np.exp(-(i - 19) / 2.0)) * (GRID[None, :] - GRID.mean())
        events += [(e, i) for e in det.update(GRID, GRID, u, None, None, index=i, time_s=i - 5.0)]
    (ev, at), = events
    assert 20 <= ev.frame <= 22 and at <= 22 and "wall=both" in ev.detail


def test_a_persistent_piv_bias_below_the_slowest_detachment_is_not_detachment():
    # PIV reads the span 0.03 px/frame too short on every pair (2x its white noise): a CUSUM with a
    # reference of 1 SD of the pair-to-pair noise would add it up; the spans' scatter about zero (which
    # holds the bias) and the reference of at least min_speed_px (0.08 px/frame) do not
    rng = np.random.default_rng(6)
    det = WallDetachmentDetector(walls_px=WALLS_F)
    for i in range(1, 120):
        u, _ = _field(i, rng=rng, noise=0.06)
        u = u + np.where(GRID < 160, 0.015, -0.015)[None, :]
        assert det.update(GRID, GRID, u, None, None, index=i, time_s=i - 5.0) == []
    assert det.noise_sd() >= 0.03


def test_a_mild_neck_is_an_hourglass_a_uniformly_thinning_pinned_gel_is_not():
    # a neck 12 % narrower than the gel near both walls (the synthetic hourglass's late depth) fires
    neck = hourglass(neck=0.87)
    assert neck[:, 128].sum() / neck[:, 40].sum() == pytest.approx(0.88, abs=0.02)
    assert [e.kind for e in _run([*BASE, neck, neck, neck])] == ["hourglass"]
    # a pinned gel thinning by 25 % everywhere (contracting along the walls, no neck) does not
    thin = slab(y0=70 + 15, y1=186 - 14)
    assert _run([*BASE, thin, thin, thin]) == []


def _sparse_validity(rng, shape, *, keep):
    """A PIV failing on a bleached, noisy gel: only ``keep`` random windows of each wall band stay valid."""
    valid = np.zeros(shape, bool)
    for cols in (np.flatnonzero((GRID >= WALLS_F[0] + 16) & (GRID <= WALLS_F[0] + 48)),
                 np.flatnonzero((GRID <= WALLS_F[1] - 16) & (GRID >= WALLS_F[1] - 48))):
        nodes = [(r, c) for r in range(shape[0]) for c in cols]
        for j in rng.choice(len(nodes), size=keep, replace=False):
            valid[nodes[j]] = True
    return valid


def _sparse_run(seed, n, **kw):
    rng = np.random.default_rng(seed)
    det = WallDetachmentDetector(walls_px=WALLS_F)
    events = []
    for i in range(1, n):
        u, _ = _field(i, rng=rng, noise=0.12, drift=(0.35, -0.2), **kw)
        valid = np.ones(u.shape, bool) if i < 15 else _sparse_validity(rng, u.shape, keep=2 + i % 2)
        events += [(e, i) for e in det.update(GRID, GRID, u, valid, None, index=i, time_s=float(i - 1))]
    return events


def test_a_holding_gel_whose_piv_loses_its_windows_is_not_detachment():
    # known truth: the gel holds (u = drift + the same white noise of 0.12 px per window throughout, no
    # pre-uncaging frames). From pair 15 on, the PIV keeps only 2-3 valid windows per wall band (it was 60):
    # the median of 2-3 windows scatters 4-5x more than that of 60, and a noise measured on the full bands
    # read its excursions as 4-5 SDs (3 of these 10 runs fired; pinned-holds:17 of the evaluation fired at
    # frame 45 on two such pairs)
    assert [s for s in range(10) if _sparse_run(s, 60)] == []
    # the same sparse PIV still finds a gel that lets go of both walls (u = -0.004 (x - c): the edges leave
    # at 0.6 px/frame, the span shrinks by 1.2 px/frame) at its first pairs, in 9 of 10 runs emitted in time
    found = [_sparse_run(s, 40, detach_at=30) for s in range(10)]
    assert all(len(ev) == 1 and 30 <= ev[0][0].frame <= 32 for ev in found)
    assert sum(ev[0][1] <= 32 for ev in found) >= 9


def _slip_field(i, rng, *, slips, detach_at=None, noise=0.02):
    """A pinned gel (u = 0) whose wall nodes let go now and then while the wall holds, then the gel leaves.

    ``slips``: frame -> (wall, px): in that pair the gel next to the wall recoils by ``px`` away from it
    (decaying into the gel over ~100 px) and stops; from ``detach_at`` on the gel leaves the left wall.
    """
    gx, _ = np.meshgrid(GRID.astype(np.float64), GRID.astype(np.float64))
    u = rng.normal(0, noise, gx.shape)
    if i in slips:
        wall, px = slips[i]
        d = gx - WALLS_F[0] if wall == "left" else WALLS_F[1] - gx
        u += (1.0 if wall == "left" else -1.0) * px * np.exp(-d / 100.0)
    if detach_at is not None and i >= detach_at:
        u += -0.004 * (gx - WALLS_F[1])
    return u


def test_a_wall_node_letting_go_is_a_partial_slip_and_the_gel_leaving_is_detachment():
    # frames every 0.5 s: a release recoils for one or two pairs (each smaller) and stops, 10-15 noise SDs;
    # the gel leaving the left wall at frame 60 keeps moving (0.6 px/frame at the wall band)
    rng = np.random.default_rng(3)
    slips = {20: ("left", 0.35), 21: ("left", 0.15), 40: ("right", 0.3)}
    det = WallDetachmentDetector(walls_px=WALLS_F)
    events = []
    for i in range(1, 80):
        u = _slip_field(i, rng, slips=slips, detach_at=60)
        ev = det.update(GRID, GRID, u, np.ones(u.shape, bool), None, index=i, time_s=0.5 * (i - 5))
        events += [(e, i) for e in ev]
    assert [(p.frame, p.end_frame) for p in det.partial_slips] == [(20, 21), (40, 40)]
    first, second = det.partial_slips
    assert first.slip_px == pytest.approx(0.5 * np.exp(-32 / 100), abs=0.1) and first.slip_left_px > 0.2
    assert second.slip_right_px > 0.15 and abs(second.slip_left_px) < 0.1
    # each is reported when it has stopped, as what it is; the old rule fired `detachment` at frame 20
    assert [(e.kind, e.frame, at) for e, at in events[:2]] == [("partial_slip", 20, 22), ("partial_slip", 40, 41)]
    assert "wall=left" in events[0][0].detail and "wall=right" in events[1][0].detail
    (ev, at), = events[2:]
    assert ev.kind == "detachment" and ev.frame == 60 and at <= 61 and "wall=left" in ev.detail
    assert "2 partial slip(s)" in ev.detail


def test_a_slip_of_one_pair_at_frames_farther_apart_than_the_recoil_still_fires_at_once():
    # frames every 20 s: the recoil of a release fits inside one pair and cannot be told from the gel leaving
    # without waiting; a strong first pair fires at once (the live latency of the evaluation's detachments)
    rng = np.random.default_rng(4)
    det = WallDetachmentDetector(walls_px=WALLS_F)
    events = []
    for i in range(1, 40):
        u = _slip_field(i, rng, slips={}, detach_at=20)
        events += [(e, i) for e in det.update(GRID, GRID, u, np.ones(u.shape, bool), None, index=i,
                                              time_s=20.0 * (i - 5))]
    (ev, at), = events
    assert ev.frame == 20 and at == 20 and det.partial_slips == []


def test_partial_slips_are_events_only_where_the_scene_asks_for_them():
    from gelstream.analysis.online import OnlineAnalysis
    from gelstream.analysis.vectorfield import VectorField

    with pytest.raises(ConfigError, match="partial_slip"):
        OnlineAnalysis(interval_s=0.5, boundary="pinned", walls_px=WALLS_F, events=("partial_slip",))
    found = {}
    for events in (("detachment",), ("detachment", "partial_slip")):
        rng = np.random.default_rng(5)
        oa = OnlineAnalysis(interval_s=0.5, boundary="pinned", walls_px=WALLS_F, events=events)
        kinds = []
        for i in range(1, 40):
            u = _slip_field(i, rng, slips={20: ("right", 0.4)}).astype(np.float32)
            f = VectorField(x=GRID, y=GRID, u=u, v=np.zeros_like(u), valid=np.ones(u.shape, bool),
                            quality=np.ones(u.shape, np.float32))
            kinds += [(e.kind, e.frame) for e in oa.update(f, None, index=i, time_s=0.5 * (i - 5)).events]
        found[events] = kinds
    assert found[("detachment",)] == [] and found[("detachment", "partial_slip")] == [("partial_slip", 20)]


def _debris() -> np.ndarray:
    """A separate bright object between the walls, 25 px above the slab, 12 % of its area."""
    y, x = np.mgrid[0:256, 0:256]
    return (y >= 5) & (y < 45) & (x >= 90) & (x < 160)


def test_debris_and_a_hole_there_from_the_start_are_no_rupture():
    """A scene that looks the same all along fires nothing, whatever lies beside the gel or inside it."""
    assert _run([slab() | _debris()] * 8) == []  # fired global_rupture at frame 3 (a 'second piece') before
    assert _run([with_hole()] * 8) == []  # fired local_rupture at frame 3 before
    assert _run([with_hole() | _debris()] * 8, enabled=("global_rupture", "local_rupture"), walls=None) == []


def test_with_debris_beside_it_the_gel_still_ruptures_and_necks_on_time():
    base = [slab() | _debris()] * 4
    for kind, shape in [("global_rupture", split()), ("local_rupture", with_hole()), ("hourglass", hourglass())]:
        events = _run([*base, *[shape | _debris()] * 3])
        assert [(e.kind, e.frame) for e in events] == [(kind, 4)], (kind, events)  # hourglass was missed before


def test_a_second_hole_opening_in_a_gel_with_one_is_local_rupture():
    y, x = np.mgrid[0:256, 0:256]
    second = (((x - 70) / 16) ** 2 + ((y - 128) / 12) ** 2) < 1
    events = _run([with_hole()] * 4 + [with_hole() & ~second] * 3)
    assert [(e.kind, e.frame) for e in events] == [("local_rupture", 4)]
