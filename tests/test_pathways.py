"""Relaxation pathways from masks: detachment, hourglass, local and global rupture, each once, on time."""

import numpy as np
import pytest

from gelstream.analysis.pathways import MASK_EVENTS, PathwayDetector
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
        ("detachment", slab(x1=170)),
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


def test_empty_masks_read_as_detachment_on_pinned_and_nothing_on_free():
    blank = np.zeros_like(slab())
    ev = _run([*BASE, blank, blank])
    assert [e.kind for e in ev] == ["detachment"]
    free = _run([*BASE, blank, blank], enabled=("local_rupture", "global_rupture"), walls=None)
    assert free == []


def test_wall_events_need_walls():
    with pytest.raises(ConfigError, match="walls_px"):
        PathwayDetector(enabled=("detachment",), walls_px=None)
    with pytest.raises(ConfigError, match="events"):
        PathwayDetector(enabled=("stall_end",), walls_px=WALLS)


def test_all_walls_letting_go_at_once_is_one_detachment():
    events = _run([*BASE, slab(x0=70, x1=190), slab(x0=72, x1=188), slab(x0=74, x1=186)])
    assert [e.kind for e in events] == ["detachment"] and events[0].frame == 4
    assert events[0].confidence == pytest.approx(1.0)


def _contracting(s, n=20, spacing=16.0, rng=None):
    from gelstream.tests.strain_truth import affine_field

    return affine_field(np.diag([s, s]), n=n, spacing=spacing, noise_px=0.01, rng=rng)


def test_wall_motion_detector_fires_when_the_wall_windows_move():
    from gelstream.analysis.pathways import WallMotionDetector

    rng = np.random.default_rng(0)
    walls = (8.0, 312.0)  # grid 20 x 16 px: columns 8 ... 312
    det = WallMotionDetector(walls_px=walls, baseline_frames=5, m_frames=2)
    events = []
    for i in range(1, 20):
        f = _contracting(1.0 if i < 12 else 0.99, rng=rng)
        events += det.update(f.x, f.u, f.v, index=i, time_s=float(i))
    assert [e.kind for e in events] == ["detachment"] and events[0].frame == 12
    assert events[0].confidence > 0.9
    left, right = det.wall_speeds(f.x, f.u, f.v)
    assert left == pytest.approx(0.01 * 152, rel=0.1) and right == pytest.approx(0.01 * 152, rel=0.1)


def test_wall_motion_detector_ignores_noise_and_slow_uniform_creep():
    from gelstream.analysis.pathways import WallMotionDetector

    rng = np.random.default_rng(1)
    det = WallMotionDetector(walls_px=(8.0, 312.0))
    for i in range(1, 40):
        f = _contracting(0.9999, rng=rng)
        assert det.update(f.x, f.u, f.v, index=i, time_s=float(i)) == []
