"""A pair the PIV did not follow is flagged: the gel's outline against the displacement field."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest

from gelstream.analysis.online import OnlineAnalysis
from gelstream.analysis.outline_motion import outline_motion, range_px
from gelstream.analysis.piv import piv
from gelstream.analysis.segmentation import segment_gel
from gelstream.analysis.vectorfield import VectorField

S = 256
X0, X1, Y0, Y1 = 48, 208, 64, 192  # the gel: a textured slab, pinned at its left edge X0


def _gel(x0: int = X0, x1: int = X1) -> np.ndarray:
    rng = np.random.default_rng(0)
    tex = cv2.GaussianBlur(rng.random((S, S)).astype(np.float32), (0, 0), 1.5)
    tex = (tex - tex.min()) / np.ptp(tex)
    yy, xx = np.mgrid[0:S, 0:S]
    gel = ((xx >= x0) & (xx <= x1) & (yy >= Y0) & (yy < Y1)).astype(np.float32)
    return 0.1 + gel * (0.5 + 0.4 * tex)


def _squeezed(img: np.ndarray, sx: float) -> np.ndarray:
    """``img`` compressed along x by ``sx`` about the column X0 (the material moves u = (sx - 1)(x - X0))."""
    m = np.array([[sx, 0, X0 * (1 - sx)], [0, 1, 0]], np.float32)
    return cv2.warpAffine(img, m, (S, S), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0.1)


def _camera(img: np.ndarray, seed: int) -> np.ndarray:
    noisy = img + np.random.default_rng(seed).normal(0, 0.02, img.shape)
    return np.clip(noisy * 4000, 0, 65535).astype(np.uint16)


def _field(sx: float, *, scale: float = 1.0) -> VectorField:
    """The exact displacement of `_squeezed` times ``scale`` on a 16-px grid (``scale=0``: a PIV that saw nothing)."""
    x = np.arange(16.0, S, 16.0)
    gx, _ = np.meshgrid(x, x)
    u = (scale * (sx - 1) * (gx - X0)).astype(np.float32)
    return VectorField(x=x, y=x, u=u, v=np.zeros_like(u), valid=np.ones(u.shape, bool),
                       quality=np.ones(u.shape, np.float32), settings={"windows": [64, 32], "window_px": 32})


def test_the_exact_field_explains_the_outline_and_a_zero_field_none():
    sx = 0.7  # the right edge moves 48 px
    a, b = segment_gel(_camera(_gel(), 1)), segment_gel(_camera(_squeezed(_gel(), sx), 2))
    exact, blind = outline_motion(a, b, _field(sx)), outline_motion(a, b, _field(sx, scale=0.0))
    assert exact.moved_px == pytest.approx(48, abs=3) and blind.moved_px == exact.moved_px
    assert exact.unexplained_px < 2.5 and not exact.unfollowed(16.0)
    assert blind.unexplained_px == pytest.approx(48, abs=3) and blind.unfollowed(16.0)


def test_the_frame_edge_is_no_outline():
    # a gel across the whole frame slid sideways: its outline (top and bottom) did not move
    img = _gel(x0=0, x1=S)
    a = segment_gel(_camera(img, 1))
    b = segment_gel(_camera(np.roll(img, 20, axis=1), 2))
    om = outline_motion(a, b, _field(1.0, scale=0.0))
    assert om.n_points > 0 and om.moved_px < 2.5 and not om.unfollowed(16.0)


def test_the_range_is_a_quarter_of_the_first_window():
    assert range_px(_field(1.0), 32) == 16.0
    bare = VectorField(x=np.arange(3.0), y=np.arange(3.0), u=np.zeros((3, 3), np.float32),
                       v=np.zeros((3, 3), np.float32), valid=np.ones((3, 3), bool), quality=np.ones((3, 3), np.float32))
    assert range_px(bare, 24) == 12.0  # no passes listed (a replay): every preset's first window is twice its last


@pytest.mark.parametrize(("sx", "flagged"), [(0.98, False), (0.8, True)])
def test_real_piv_followed_or_not(sx, flagged):
    # 2 % contraction: PIV follows it; 20 % in one pair (the right edge moves 32 px, twice what the 64-px first
    # window follows): the balanced preset's field is wrong there and the pair is flagged
    a, b = _camera(_gel(), 1), _camera(_squeezed(_gel(), sx), 2)
    f = piv(a, b, preset="balanced")
    om = outline_motion(segment_gel(a), segment_gel(b), f)
    assert om.moved_px == pytest.approx(160 * (1 - sx), abs=3)
    assert om.unfollowed(range_px(f, 32)) is flagged


def test_online_analysis_counts_unfollowed_pairs_and_warns_once(caplog):
    sx = 0.7
    f0 = _gel()
    frames = [_camera(f0, 1), _camera(_squeezed(f0, 0.99), 2), _camera(_squeezed(f0, 0.99 * sx), 3),
              _camera(_squeezed(f0, 0.99 * sx * sx), 4)]
    fields = [_field(0.99), _field(sx, scale=0.0), _field(sx, scale=0.0)]  # the second and third pair: not seen
    oa = OnlineAnalysis(interval_s=1.0)
    oa.observe_frame(frames[0], index=0)
    flags = []
    with caplog.at_level(logging.WARNING, logger="gelstream.analysis.online"):
        for i, fld in enumerate(fields, start=1):
            m = oa.update(fld, frames[i], index=i, time_s=float(i)).metrics
            flags.append(m["unfollowed_pair"])
            assert np.isfinite(m["outline_motion_px"]) and np.isfinite(m["outline_unexplained_px"])
    assert flags == [0.0, 1.0, 1.0]
    assert oa.summary()["n_unfollowed_pairs"] == 2.0
    assert sum("not measured" in r.getMessage() for r in caplog.records) == 1


def test_the_run_summary_says_how_many_pairs_were_not_followed(capsys):
    from gelstream.commands._summary import print_summary

    print_summary({"run_stop": {"analysis_summary": {"n_unfollowed_pairs": 2.0}}}, title="t")
    assert "pairs the PIV did not follow: 2 " in capsys.readouterr().out
    print_summary({"run_stop": {"analysis_summary": {"n_unfollowed_pairs": 0.0}}}, title="t")
    assert "did not follow" not in capsys.readouterr().out


def test_a_gel_torn_in_two_or_cracked_is_no_unfollowed_motion():
    from gelstream.tests.gel_images import render, slab, split

    # both pieces stay where they were (a zero field is exact): the 26-px gap's new edges are no motion to
    # explain; the earlier outline across the gap lies at most half the gap from the later one
    a, b = segment_gel(render(slab(), seed=1)), segment_gel(render(split(), seed=2))
    assert len(b.component_areas_px) == 2
    om = outline_motion(a, b, _field(1.0, scale=0.0))
    assert om.moved_px > 16 and om.unexplained_px <= 13.5 and not om.unfollowed(16.0)
