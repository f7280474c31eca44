"""stream/codec.py: frames, pairs, fields and events to parts and back, exactly; a broken rule is a counted error."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gelstream.analysis.events import Event
from gelstream.analysis.vectorfield import VectorField
from gelstream.contract.frame import Frame
from gelstream.errors import ProtocolError
from gelstream.stream import codec
from gelstream.stream import messages as m
from gelstream.stream.stage import classify, count_bad


def _wire(parts: list) -> m.Message:
    """What a peer receives: plain bytes of every part."""
    return m.decode([bytes(memoryview(p)) for p in parts])


def _field(ny: int = 3, nx: int = 4, seed: int = 0) -> VectorField:
    rng = np.random.default_rng(seed)
    return VectorField(x=np.arange(nx, dtype=np.float32) * 16 + 8, y=np.arange(ny, dtype=np.float32) * 16 + 8,
                       u=rng.normal(size=(ny, nx)).astype(np.float32), v=rng.normal(size=(ny, nx)).astype(np.float32),
                       valid=rng.random((ny, nx)) > 0.3, quality=rng.random((ny, nx)).astype(np.float32),
                       settings={"preset": "fast", "predictor_used": True, "passes_run": [64, 32], "obj": object()})


def test_a_frame_comes_back_equal_with_its_truth_scalars_and_arrays():
    img = np.arange(12 * 10, dtype=">u2").reshape(12, 10)  # big-endian on purpose: travels little-endian
    u = np.linspace(-1, 1, 120, dtype=np.float32).reshape(12, 10)
    frame = Frame(index=7, time_s=-1.5, image=img, wall_time=123.0,
                  truth={"u_px": u, "detached": np.bool_(True), "mean_areal_hencky": np.float64(-0.01), "n": 3},
                  uncaging_signal=2.5)
    seq, back = codec.frame_from(_wire(codec.frame_parts("r", 4, frame)))
    assert seq == 4 and (back.index, back.time_s, back.wall_time, back.uncaging_signal) == (7, -1.5, 123.0, 2.5)
    np.testing.assert_array_equal(back.image, img)
    assert back.image.dtype == np.dtype("<u2")
    np.testing.assert_array_equal(back.truth["u_px"], u)
    assert back.truth["detached"] is True and back.truth["mean_areal_hencky"] == -0.01 and back.truth["n"] == 3
    _, again = codec.frame_from(_wire(codec.frame_parts("r", 4, frame, uncaging_signal=9.0)))
    assert again.uncaging_signal == 9.0


@pytest.mark.parametrize("send_prev", [True, False])
def test_a_pair_carries_the_later_image_and_the_earlier_only_when_asked(send_prev):
    rng = np.random.default_rng(1)
    a, b = (rng.integers(0, 4000, (16, 24), dtype=np.uint16) for _ in range(2))
    prev = Frame(index=3, time_s=1.0, image=a, wall_time=1.0, truth={"u_px": np.ones((16, 24))})
    cur = Frame(index=5, time_s=2.0, image=b, wall_time=2.0, truth={"u_px": np.ones((16, 24))})
    parts = codec.pair_parts("r", 9, prev, cur, send_prev=send_prev, use_predictor=not send_prev)
    msg = _wire(parts)
    pair = codec.pair_from(msg)
    assert (pair.seq, pair.index, pair.prev_index, pair.time_s, pair.prev_time_s) == (9, 5, 3, 2.0, 1.0)
    assert pair.use_predictor is (not send_prev)
    np.testing.assert_array_equal(pair.image, b)
    assert [s.name for s in msg.header.buffers] == (["image", "prev_image"] if send_prev else ["image"])
    if send_prev:
        np.testing.assert_array_equal(pair.prev_image, a)
    else:
        assert pair.prev_image is None
    # no truth travels to a worker, and each image is sent at most once
    assert sum(len(bytes(memoryview(p))) for p in parts[2:]) == (2 if send_prev else 1) * a.nbytes


def test_a_field_comes_back_exactly_with_json_settings_and_no_image():
    fld = _field()
    pair = codec.Pair(seq=3, index=3, time_s=1.5, wall_time=10.0, prev_index=2, prev_time_s=1.0,
                      image=np.zeros((4, 4), np.uint8), prev_image=None)
    parts = codec.field_parts("r", pair, fld, worker="w1", timings_s={"piv_s": 0.25}, nonfinite_px=2, blank=False)
    msg = _wire(parts)
    assert [s.name for s in msg.header.buffers] == list(codec.FIELD_KEYS)
    res = codec.field_from(msg)
    assert (res.seq, res.index, res.time_s, res.wall_time, res.worker) == (3, 3, 1.5, 10.0, "w1")
    assert (res.nonfinite_px, res.blank, res.error, res.timings_s) == (2, False, "", {"piv_s": 0.25})
    for k in codec.FIELD_KEYS:
        np.testing.assert_array_equal(getattr(res.field, k), getattr(fld, k))
    assert res.field.valid.dtype == bool and res.field.u.dtype == np.float32
    assert res.settings == {"preset": "fast", "predictor_used": True, "passes_run": [64, 32]}  # object() dropped


def test_an_error_result_has_no_buffers_and_a_field_or_error_is_required():
    pair = codec.Pair(seq=2, index=2, time_s=0.0, wall_time=0.0, prev_index=1, prev_time_s=0.0,
                      image=np.zeros((4, 4), np.uint8), prev_image=None)
    res = codec.field_from(_wire(codec.field_parts("r", pair, None, worker="w", error="piv_error: ValueError")))
    assert res.field is None and res.error == "piv_error: ValueError" and res.settings == {}
    with pytest.raises(ProtocolError):
        codec.field_parts("r", pair, None, worker="w")
    with pytest.raises(ProtocolError):
        codec.field_parts("r", pair, _field(), worker="w", error="x")


def test_a_field_whose_arrays_disagree_with_its_grid_is_a_counted_codec_error():
    named = [("x", np.zeros(4, np.float32)), ("y", np.zeros(3, np.float32)), ("u", np.zeros((2, 4), np.float32)),
             ("v", np.zeros((3, 4), np.float32)), ("valid", np.ones((3, 4), bool)),
             ("quality", np.ones((3, 4), np.float32))]
    h = m.ResultHeader(run_id="r", seq=1, index=1, time_s=0, wall_time=0, worker="w", buffers=m.buffer_specs(named))
    msg = _wire(m.encode(h, [a for _, a in named]))
    with pytest.raises(codec.CodecError) as err:
        codec.field_from(msg)
    assert classify(err.value) == "bad_result_buffers"
    counts: Counter = Counter()
    import logging

    count_bad(err.value, counts, logging.getLogger("t"), where="test")
    assert counts == {"bad_result_buffers": 1, "bad_messages": 1}


def test_an_event_comes_back_equal():
    ev = Event("detachment", 30, 12.5, 0.9, "left wall", emitted_frame=32)
    back = codec.event_from(_wire(codec.event_parts("r", ev)))
    assert back == ev
    unknown = codec.event_from(_wire(codec.event_parts("r", Event("stall_end", 3, 1.0, 1.5, ""))))
    assert unknown.emitted_frame is None and unknown.confidence == 1.0  # clipped into [0, 1]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(shapes=st.lists(st.lists(st.integers(0, 5), max_size=3), min_size=6, max_size=6),
       names=st.permutations(list(codec.FIELD_KEYS)), error=st.sampled_from(["", "x"]))
def test_decoding_a_result_or_pair_of_any_shapes_never_escapes(shapes, names, error):
    named = [(n, np.zeros(s, np.float32)) for n, s in zip(names, shapes, strict=True)]
    h = m.ResultHeader(run_id="r", seq=1, index=1, time_s=0, wall_time=0, worker="w", error=error,
                       buffers=m.buffer_specs(named))
    try:
        res = codec.field_from(_wire(m.encode(h, [a for _, a in named])))
    except ProtocolError:
        return
    assert error or res.field.u.shape == (res.field.y.size, res.field.x.size)
    ph = m.PairHeader(run_id="r", seq=1, index=1, time_s=0, wall_time=0, prev_index=0, prev_time_s=0,
                      buffers=m.buffer_specs(named[:2]))
    try:
        codec.pair_from(_wire(m.encode(ph, [a for _, a in named[:2]])))
    except ProtocolError:
        pass
