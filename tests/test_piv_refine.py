"""The refinement passes of the final window (``refine_px``): against the exact displacement of synthetic pairs."""

import numpy as np
import pytest

from gelstream.analysis import synthetic_images as si
from gelstream.analysis.piv import piv
from gelstream.errors import ConfigError

N = 384
C = (N - 1) / 2


def _rms(r, pair) -> float:
    tu, tv = pair.truth(r.x, r.y)
    return float(np.sqrt(np.mean((r.u - tu)[r.valid] ** 2 + (r.v - tv)[r.valid] ** 2) / 2))


def test_a_strong_contraction_converges_over_extra_passes():
    """a = 0.05 (±9.6 px at the frame's edge): one 32 px pass after the 64 px pass is 3x off; refined, < 0.01 px."""
    p = si.particle_pair((N, N), si.contraction_field(0.05, C, C), seed=4)
    once = piv(p.frame_a, p.frame_b, preset="balanced", refine_passes=0)
    r = piv(p.frame_a, p.frame_b, preset="balanced")
    assert once.settings["corrections_px"][0] > 0.2 and len(once.settings["corrections_px"]) == 1
    assert r.settings["passes_run"][:2] == [64, 32] and len(r.settings["passes_run"]) > 2
    assert _rms(once, p) > 0.015 and _rms(r, p) < 0.01


def test_a_predictor_from_another_motion_is_corrected():
    """The previous pair shifted by (1.5, -1) px; this one contracts: the predicted pass alone is 0.08 px off."""
    q = si.particle_pair((N, N), si.uniform_field(1.5, -1.0), seed=5)
    pred = piv(q.frame_a, q.frame_b, preset="balanced")
    p = si.particle_pair((N, N), si.contraction_field(0.02, C, C), seed=6)
    once = piv(p.frame_a, p.frame_b, preset="balanced", predictor=pred, refine_passes=0)
    r = piv(p.frame_a, p.frame_b, preset="balanced", predictor=pred)
    assert r.settings["predictor_used"] and not r.settings.get("predictor_rejected")
    assert _rms(once, p) > 0.04 and _rms(r, p) < 0.01


def test_small_motion_runs_no_extra_pass():
    p = si.particle_pair((N, N), si.uniform_field(0.37, -0.21), seed=7)
    r = piv(p.frame_a, p.frame_b, preset="balanced")
    assert r.settings["passes_run"] == [64, 32] and r.settings["corrections_px"][0] < 0.2
    assert _rms(r, p) < 0.01


@pytest.mark.parametrize(("key", "value"), [("refine_px", 0.0), ("refine_px", -1.0), ("refine_passes", -1)])
def test_bad_refine_settings_name_the_parameter(key, value):
    with pytest.raises(ConfigError, match=key):
        piv(np.zeros((64, 64)), np.zeros((64, 64)), preset="balanced", **{key: value})
