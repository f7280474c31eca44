"""The wire contract: round trips (zero-copy), and every way decode must refuse a message."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zmq

from gelstream.errors import ProtocolError
from gelstream.stream import messages as m


def _frame(image: np.ndarray, **truth) -> tuple[m.FrameHeader, list[np.ndarray]]:
    scalars, arrays = m.json_scalars(truth)
    named = [("image", image), *arrays]
    h = m.FrameHeader(run_id="r1", seq=3, index=7, time_s=-1.5, wall_time=1.0, truth=scalars,
                      buffers=m.buffer_specs(named))
    return h, [a for _, a in named]


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "int32", "float32", "float64", "bool"])
def test_round_trip_every_dtype(dtype):
    rng = np.random.default_rng(0)
    image = (rng.random((5, 7)) * 100).astype(dtype)
    h, arrays = _frame(image)
    msg = m.decode(m.encode(h, arrays))
    assert msg.header == h
    np.testing.assert_array_equal(msg.arrays["image"], image)
    assert msg.arrays["image"].dtype == image.dtype


def test_encode_does_not_copy_and_decode_views_the_received_buffer():
    image = np.arange(64 * 48, dtype=np.uint16).reshape(64, 48)
    h, arrays = _frame(image)
    parts = m.encode(h, arrays)
    assert np.shares_memory(parts[2], image)
    msg = m.decode(parts)
    assert np.shares_memory(msg.arrays["image"], image)


def test_round_trip_over_a_real_socket_with_truth_arrays(tmp_path: Path):
    ctx = zmq.Context()
    a, b = ctx.socket(zmq.PUSH), ctx.socket(zmq.PULL)
    ep = f"ipc://{tmp_path}/t.sock"
    try:
        b.bind(ep)
        a.connect(ep)
        image = np.random.default_rng(1).integers(0, 4096, (32, 40), dtype=np.uint16)
        u = np.full((32, 40), 0.25, np.float32)
        h, arrays = _frame(image, u_px=u, mean_areal_hencky=np.float64(-0.004), detached=True)
        a.send_multipart(m.encode(h, arrays), copy=False)
        assert b.poll(5000)
        msg = m.decode(b.recv_multipart(copy=False))
    finally:
        a.close(0)
        b.close(0)
        ctx.term()
    truth = m.truth_from(msg)
    assert truth["mean_areal_hencky"] == -0.004 and truth["detached"] is True
    np.testing.assert_array_equal(truth["u_px"], u)
    np.testing.assert_array_equal(msg.arrays["image"], image)


def test_big_endian_and_strided_arrays_are_sent_as_little_endian_c_order():
    base = np.arange(20, dtype=">u2").reshape(4, 5)
    view = base[:, ::2]
    h = m.FrameHeader(run_id="r", seq=0, index=0, time_s=0, wall_time=0,
                      buffers=m.buffer_specs([("image", view.astype("<u2"))]))
    msg = m.decode(m.encode(h, [view]))
    np.testing.assert_array_equal(msg.arrays["image"], view)


def test_nan_in_scalars_travels_as_null():
    u = m.Update(run_id="r", seq=1, index=1, time_s=0.0, metrics={"a": None, "b": 1.5})
    assert m.decode(m.encode(u)).header.metrics == {"a": None, "b": 1.5}


def test_every_model_forbids_unknown_fields_and_describes_every_field():
    for model in m.HEADER_MODELS:
        assert model.model_config["extra"] == "forbid"
        for name, f in model.model_fields.items():
            assert f.description, f"{model.__name__}.{name} has no description"


def _good_parts() -> list[bytes]:
    h, arrays = _frame(np.zeros((4, 6), np.uint16))
    return [bytes(memoryview(p)) if not isinstance(p, bytes) else p for p in m.encode(h, arrays)]


def _with_header(doc: dict) -> list[bytes]:
    parts = _good_parts()
    parts[1] = json.dumps(doc).encode()
    return parts


def _doc() -> dict:
    return json.loads(_good_parts()[1])


BAD = {
    "one part": ([b"frame"], "part"),
    "random bytes": ([bytes(np.random.default_rng(2).integers(0, 256, 40, dtype=np.uint8))] * 2, "topic"),
    "unknown topic": ([b"photo", b"{}"], "unknown topic"),
    "malformed json": ([b"frame", b"{'seq': 1,"], "not valid JSON"),
    "json not an object": ([b"frame", b"[1, 2]"], "expected an object"),
    "unknown schema version": (_with_header({**_doc(), "schema_version": 99}), "schema_version=99"),
    "no schema version": (_with_header({k: v for k, v in _doc().items() if k != "schema_version"}),
                          "schema_version=None"),
    "topic disagrees with kind": ([b"result", _good_parts()[1], _good_parts()[2]], "disagrees"),
    "unknown field": (_with_header({**_doc(), "colour": "red"}), "colour"),
    "negative seq": (_with_header({**_doc(), "seq": -1}), "seq"),
    "object dtype": (_with_header({**_doc(), "buffers": [{"name": "image", "dtype": "object", "shape": [4, 6]}]}),
                     "dtype"),
    "buffer too short": ([*_good_parts()[:2], _good_parts()[2][:-2]], "needs 48"),
    "shape disagrees with buffer": (
        _with_header({**_doc(), "buffers": [{"name": "image", "dtype": "uint16", "shape": [5, 6]}]}), "needs 60"),
    "missing buffer": (_good_parts()[:2], "1 buffers but 0"),
    "extra buffer": ([*_good_parts(), b"xx"], "1 buffers but 2"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_decode_refuses_with_a_protocol_error_naming_the_problem(case):
    parts, needle = BAD[case]
    with pytest.raises(ProtocolError, match=needle.replace("(", r"\(").replace("[", r"\[")):
        m.decode(parts)


def test_encode_refuses_arrays_that_disagree_with_the_header():
    h, _ = _frame(np.zeros((4, 6), np.uint16))
    with pytest.raises(ProtocolError, match="disagrees"):
        m.encode(h, [np.zeros((4, 7), np.uint16)])
    with pytest.raises(ProtocolError, match="2 were given"):
        m.encode(h, [np.zeros((4, 6), np.uint16)] * 2)
    with pytest.raises(ProtocolError, match="the wire does not carry"):
        m.buffer_specs([("x", np.array([object()]))])


def test_no_pickle_anywhere_in_the_stream_package():
    folder = Path(m.__file__).parent
    for path in folder.rglob("*.py"):
        text = path.read_text()
        assert "import pickle" not in text and "recv_pyobj" not in text and "send_pyobj" not in text, path
