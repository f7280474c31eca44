"""Each artefact against the detectors, through the in-process chain (PIV + OnlineAnalysis), small and quick."""

import pytest

from gelstream.tools.eval_detect import RunSpec, run_chain


def _spec(motion, **kw):
    h, w, gw, gh = 128, 176, 148, 76
    src = dict(kind="synthetic", motion=motion, n_frames=24, height_px=h, width_px=w, seed=kw.pop("seed", 5),
               strain_rate_per_frame=0.01, detach_frame=14, detach_wall="both", uncaging_frame=4, flash_frames=[],
               defocus_frames=[], bleach_per_min=0.0, drift_px_per_frame=(0.0, 0.0), noise_rel=0.02,
               texture="particles", gel_width_px=gw, gel_height_px=gh)
    src.update(kw)
    cx = (w - 1) / 2
    walls = None if motion == "free" else (cx - gw / 2, cx + gw / 2)
    return RunSpec("test", 0, src, walls)


ARTEFACTS = {
    "flash": {"flash_frames": [4, 11]},
    "bleach": {"bleach_per_min": 5.0},
    "defocus": {"defocus_frames": [9, 10]},
    "drift": {"drift_px_per_frame": (0.5, -0.4)},
    "noise": {"noise_rel": 0.06},
}


@pytest.mark.parametrize("artefact", list(ARTEFACTS))
def test_a_still_gel_fires_nothing_under(artefact):
    r = run_chain(_spec("still", **ARTEFACTS[artefact]))
    assert r.events == [], r.events
    if artefact in ("flash", "defocus"):
        assert r.flagged_bad == r.truth_bad and r.summary["n_bad_frames"] == 2


@pytest.mark.parametrize("texture", ["filaments", "photo"])
def test_motion_along_the_walls_while_pinned_is_not_detachment(texture):
    # pinned-holds: all of the contraction along the walls, with drift and a flash on top
    r = run_chain(_spec("pinned-holds", texture=texture, drift_px_per_frame=(0.4, 0.3), flash_frames=[4]))
    kinds = [e["kind"] for e in r.events]
    assert "detachment" not in kinds and "hourglass" not in kinds
    stall = [e for e in r.events if e["kind"] == "stall_end"]
    assert stall and stall[0]["frame"] >= 5  # the contraction starts after the uncaging frame


@pytest.mark.parametrize("wall", ["left", "right"])
def test_detachment_from_one_wall_with_a_flash_at_it(wall):
    r = run_chain(_spec("pinned-detach", detach_wall=wall, flash_frames=[4, 16], drift_px_per_frame=(-0.3, 0.2)))
    (det,) = [e for e in r.events if e["kind"] == "detachment"]
    assert 14 <= det["frame"] <= 16 and det["emitted_frame"] <= 16 and f"wall={wall}" in det["detail"]


def test_without_pre_uncaging_frames_the_stall_is_not_made_up():
    r = run_chain(_spec("free", uncaging_frame=0, flash_frames=[0]))
    assert [e for e in r.events if e["kind"] == "stall_end"] == []
    assert r.summary["stall_reason_code"] == 1 and r.summary["stall_boundary_reason_code"] == 1


def test_a_holding_gel_thinning_noisy_and_bleaching_without_a_baseline_is_not_detachment():
    # the evaluation's one false detachment (pinned-holds:17), spelled out: known truth, the gel never lets go
    # (all of its contraction, 18 % of its height, is along the walls); no pre-uncaging frames and the flash at
    # frame 0 (the first good pair has no quiet pair before it); filaments at 4.9 % noise, bleaching 4.2 %/min
    # (the signal halves by frame 45, and the PIV keeps 2-4 valid windows per wall band there, of ~10)
    src = dict(kind="synthetic", motion="pinned-holds", n_frames=53, height_px=224, width_px=288, seed=6017,
               strain_rate_per_frame=0.0081, detach_frame=52, detach_wall="both", uncaging_frame=0,
               flash_frames=[0], defocus_frames=[14, 49], bleach_per_min=4.23, drift_px_per_frame=(0.366, -0.214),
               noise_rel=0.049, texture="filaments", gel_width_px=242, gel_height_px=128)
    r = run_chain(RunSpec("test", 0, src, (22.5, 264.5)))
    assert [e for e in r.events if e["kind"] == "detachment"] == []
    assert r.peak_evidence < 0.8
