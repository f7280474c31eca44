"""A frame's image-only work done beforehand (aggregator thread) gives exactly what the inline path gives."""

import json

import numpy as np
import pytest

from gelstream.analysis import piv
from gelstream.analysis.online import OnlineAnalysis, PreparedFrame
from gelstream.tools.bench_live import contraction_stack


@pytest.fixture(scope="module")
def pairs():
    stack = contraction_stack(160, 6, rate=0.01)
    fields = [piv(stack[i - 1], stack[i], preset="fast") for i in range(1, len(stack))]
    return stack, fields


def _run(stack, fields, *, prepared: str, **kw):
    a = OnlineAnalysis(interval_s=1.0, **kw)
    out = []
    for i, img in enumerate(stack):
        prep = None
        if prepared == "job":
            prep = a.frame_job(img)()
        elif prepared == "stale":  # made with other walls (they moved since): must be redone
            good = a.frame_job(img)()
            prep = PreparedFrame(good.stats, good.seg, (0.0, 1.0))
        if i == 0:
            a.observe_frame(img, index=0, prepared=prep)
            continue
        u = a.update(fields[i - 1], img, index=i, time_s=float(i), prepared=prep)
        out.append((u.metrics, {k: np.asarray(v) for k, v in u.maps.items()}))
    return out


@pytest.mark.parametrize("kw", [{}, {"boundary": "pinned", "walls_px": (12.0, 148.0), "events": ("detachment",)}])
@pytest.mark.parametrize("how", ["job", "stale"])
def test_prepared_frames_give_the_inline_metrics_bitwise(pairs, kw, how):
    stack, fields = pairs
    ref = _run(stack, fields, prepared="none", **kw)
    got = _run(stack, fields, prepared=how, **kw)
    for (m0, maps0), (m1, maps1) in zip(ref, got, strict=True):
        assert json.dumps(m0, sort_keys=True) == json.dumps(m1, sort_keys=True)  # NaN-safe, exact
        assert maps0.keys() == maps1.keys()
        for k in maps0:
            np.testing.assert_array_equal(maps0[k], maps1[k])
    assert any(np.isfinite(m["gel_area_um2"]) for m, _ in ref)  # the mask path really ran
