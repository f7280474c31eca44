"""Decoding is total: any bytes in any part give a Message or a ProtocolError, never another exception.

Property-based (hypothesis) over random parts and over mutations of valid
messages of every kind, plus the named classes an adversarial probe found
(deep nesting, huge integers, shapes whose int64 product wraps to zero).
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gelstream.errors import ProtocolError
from gelstream.stream import messages as m


def _valid_messages() -> list[list[bytes]]:
    image = np.arange(12, dtype=np.uint16).reshape(3, 4)
    u = np.zeros((2, 2), np.float32)
    frame = m.FrameHeader(run_id="r", seq=1, index=1, time_s=0.5, wall_time=1.0,
                          buffers=m.buffer_specs([("image", image)]))
    pair = m.PairHeader(run_id="r", seq=2, index=2, time_s=1.0, wall_time=1.0, prev_index=1, prev_time_s=0.5,
                        buffers=m.buffer_specs([("prev_image", image), ("image", image)]))
    headers: list[tuple[Any, list[np.ndarray]]] = [
        (frame, [image]),
        (pair, [image, image]),
        (m.Ready(run_id="r", worker="w", credit=2, done_seq=3), []),
        (m.Received(run_id="r", seqs=[1, 2, 3]), []),
        (m.Heartbeat(run_id="r", sender="source", wall_time=2.0), []),
        (m.RunStop(run_id="r", reason="completed", wall_time=3.0, counts={"results": 3}), []),
    ]
    out = []
    for header, arrays in headers:
        out.append([bytes(memoryview(p)) for p in m.encode(header, arrays)])
    fields = m.ResultHeader.model_fields
    if "buffers" in fields:
        doc = {"kind": "result", "schema_version": m.SCHEMA_VERSION, "run_id": "r", "seq": 2, "index": 2,
               "time_s": 1.0, "wall_time": 1.0, "worker": "w",
               "buffers": [{"name": "u", "dtype": "float32", "shape": [2, 2]}]}
        out.append([b"result", json.dumps(doc).encode(), u.tobytes()])
    return out


VALID = _valid_messages()

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(1 << 80), max_value=1 << 80)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20,
)


def _decode_is_total(parts: list[bytes]) -> None:
    try:
        msg = m.decode(parts)
    except ProtocolError:
        return
    assert isinstance(msg, m.Message)
    for arr in msg.arrays.values():  # what is returned is usable: sizes agree with the declared shapes
        assert arr.size == int(np.prod(arr.shape))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.binary(max_size=64), max_size=5))
def test_random_parts_never_escape(parts):
    _decode_is_total(parts)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(which=st.integers(0, len(VALID) - 1), key=st.text(max_size=12), value=json_values,
       path_choice=st.integers(0, 50), extra_part=st.binary(max_size=32), mode=st.integers(0, 5))
def test_mutated_valid_messages_never_escape(which, key, value, path_choice, extra_part, mode):
    parts = list(VALID[which])
    doc = json.loads(parts[1])
    keys = sorted(doc)
    target = keys[path_choice % len(keys)]
    if mode == 0:
        doc[target] = value
    elif mode == 1:
        doc[key] = value
    elif mode == 2 and doc.get("buffers"):
        doc["buffers"][0]["shape"] = value
    elif mode == 3:
        parts.append(extra_part)
    elif mode == 4 and len(parts) > 2:
        parts[2] = extra_part
    else:
        parts[0] = extra_part or b"x"
    parts[1] = json.dumps(doc, allow_nan=True).encode()
    _decode_is_total(parts)


@settings(max_examples=200, deadline=None)
@given(which=st.integers(0, len(VALID) - 1), pos=st.integers(0, 10_000), byte=st.integers(0, 255))
def test_flipped_header_bytes_never_escape(which, pos, byte):
    parts = list(VALID[which])
    header = bytearray(parts[1])
    header[pos % len(header)] = byte
    parts[1] = bytes(header)
    _decode_is_total(parts)


def _frame_doc(**changes: Any) -> dict[str, Any]:
    doc = json.loads(VALID[0][1])
    doc.update(changes)
    return doc


@pytest.mark.parametrize("header, what", [
    (b'{"a":' * 100_000 + b"1" + b"}" * 100_000, "nests deeper"),
    (b'[' * 50_000 + b']' * 50_000, "nests deeper|JSON list"),
    (json.dumps(_frame_doc(truth={"a": {"b": {"c": {"d": {"e": {"f": {"g": {"h": {"i": {"j": {"k": {"l": {
        "m": {"n": {"o": {"p": {"q": 1}}}}}}}}}}}}}}}}})).encode(), "nests deeper"),
    (json.dumps(_frame_doc()).replace('"seq": 1', '"seq": ' + "9" * 5000).encode(), "JSON cannot hold|int64"),
    (json.dumps(_frame_doc(seq=2 ** 70)).encode(), "int64"),
    (json.dumps(_frame_doc(time_s=float("inf"))).encode(), "non-finite"),
])
def test_named_attack_headers_are_protocol_errors(header, what):
    with pytest.raises(ProtocolError, match=what):
        m.decode([b"frame", header, VALID[0][2]])


@pytest.mark.parametrize("shape", [[2 ** 70, 1], [2 ** 32, 2 ** 32], [1 << 21, 0], [1, 1, 1, 1, 1], [-1, 4]])
def test_buffer_shapes_must_be_small_non_negative_and_match_the_bytes(shape):
    doc = _frame_doc()
    doc["buffers"][0]["shape"] = shape
    with pytest.raises(ProtocolError):
        m.decode([b"frame", json.dumps(doc).encode(), b""])


def test_a_wrapping_shape_product_is_not_taken_for_an_empty_buffer():
    """[2^32, 2^32] of uint16 wraps to 0 bytes in int64; it must not decode as an empty array."""
    doc = _frame_doc()
    doc["buffers"][0]["shape"] = [1 << 20, 1 << 20]
    with pytest.raises(ProtocolError, match="needs"):
        m.decode([b"frame", json.dumps(doc).encode(), b""])
