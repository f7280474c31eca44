"""The wire contract: pydantic headers and multipart encode/decode.

Every message is multipart ``[topic, header-json, buffer...]``. The header is
one of the models below (``extra="forbid"``, every field described, a
``schema_version``); it lists the raw buffers that follow (name, dtype,
shape), which travel as numpy memory sent with ``copy=False``. Nothing is
pickled. A run is a document stream in the manner of Bluesky's event-model:
``run_start`` -> ``descriptor`` -> ``frame``/``pair``/``result`` (with ``seq``)
-> ``run_stop``; ``heartbeat`` and ``ready`` are control messages.

`decode` raises `ProtocolError` for anything that breaks the contract:
too few parts, a topic that is not a known document kind, malformed JSON,
an unknown ``schema_version``, a header the model rejects, a buffer count or
a buffer size that disagrees with the declared dtype and shape.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from gelstream.errors import ProtocolError

SCHEMA_VERSION = 2
"""Version of the wire contract; bumped whenever a header or a name changes (2: each frame crosses once,
pairs without truth and with an optional ``prev_image``, results without the image)."""

ALLOWED_DTYPES = (
    "uint8", "uint16", "uint32", "uint64", "int8", "int16", "int32", "int64",
    "float32", "float64", "bool",
)  # fmt: skip
"""Buffer dtypes accepted on the wire (little-endian numeric only; no objects)."""

MAX_HEADER_BYTES = 1 << 20
"""Largest header accepted (a run-start with its full scene is a few KiB)."""
MAX_JSON_DEPTH = 16
"""Deepest nesting of objects and arrays a header may have (ours need 6)."""
MAX_JSON_NODES = 200_000
"""Most values (objects, arrays, scalars) a header may hold."""
INT64_MIN, INT64_MAX = -(1 << 63), (1 << 63) - 1
MAX_NDIM = 4
"""Most axes a buffer may have."""
MAX_DIM = 1 << 20
"""Longest axis a buffer may declare; the product must also match the bytes that arrived."""


class _Header(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_version: Literal[2] = Field(SCHEMA_VERSION, description="Wire contract version.")
    run_id: str = Field(description="Identifier of the run this message belongs to.")


class BufferSpec(BaseModel):
    """One raw buffer following the header."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(description="What the buffer holds (e.g. 'image', 'prev_image', 'u', 'truth.u_px').")
    dtype: Literal[ALLOWED_DTYPES] = Field(description="numpy dtype name (little-endian).")  # type: ignore[valid-type]
    shape: list[Annotated[int, Field(ge=0, le=MAX_DIM)]] = Field(
        max_length=MAX_NDIM, description="Array shape (C order)."
    )
    units: str = Field("", description="Units of the values ('' if dimensionless or counts).")


class DataKey(BaseModel):
    """One key a descriptor declares (event-model style)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    dtype: str = Field(description="numpy dtype name, or 'number' / 'string' for scalars.")
    shape: list[int | None] = Field(description="Shape; None for an axis known only at run time; [] for scalars.")
    units: str = Field("", description="Units ('' if dimensionless or counts).")
    description: str = Field("", description="What the key holds.")


class RunStart(_Header):
    """First document of a run: the full scene and where the software came from."""

    kind: Literal["run_start"] = Field("run_start", description="Document kind.")
    scene: dict[str, Any] = Field(description="The full scene config (Scene.model_dump(mode='json')).")
    versions: dict[str, str] = Field(description="Package versions (gelstream, numpy, pyzmq, libzmq, ...).")
    wall_time: float = Field(description="Unix time the run started, s.")
    shape: list[int] = Field(description="Frame shape (rows, cols), px.")
    dtype: str = Field(description="Frame dtype (numpy name).")
    interval_s: float = Field(description="Frame interval, s.")
    n_frames: int | None = Field(description="Number of frames the source will produce (None: live).")
    has_truth: bool = Field(description="Frames carry ground truth (simulated source).")
    truth_meta: dict[str, Any] = Field(default_factory=dict, description="Run-level ground truth (JSON scalars).")


class Descriptor(_Header):
    """Declares every key of a stream of documents: dtype, shape, units."""

    kind: Literal["descriptor"] = Field("descriptor", description="Document kind.")
    stream: str = Field(description="Name of the stream described ('frames', 'results').")
    keys: dict[str, DataKey] = Field(description="Every key with its dtype, shape and units.")


class FrameHeader(_Header):
    """One raw frame, source -> aggregator: every frame of the run travels once, for recording and analysis."""

    kind: Literal["frame"] = Field("frame", description="Document kind.")
    seq: int = Field(ge=0, description="Sequence number in the run (0-based, no gaps unless reported).")
    index: int = Field(description="The source's frame index.")
    time_s: float = Field(description="Acquisition time since uncaging, s.")
    wall_time: float = Field(description="Unix time the source produced the frame, s.")
    truth: dict[str, Any] = Field(default_factory=dict, description="Scalar ground truth (arrays travel as buffers).")
    reason: str = Field("", description="A note from the source ('' normally).")
    uncaging_signal: float | None = Field(
        None, description="Robust mean of the uncaging channel in this frame (else of the image); only "
        "the analysed channel's image travels."
    )
    buffers: list[BufferSpec] = Field(description="The buffers that follow: 'image', then 'truth.<key>' arrays.")


class PairHeader(_Header):
    """A unit of work, source -> one worker: the pair (seq - 1, seq), keyed by its later frame.

    It carries ``image`` (frame ``seq``) and, unless the worker already holds frame ``seq - 1`` (the
    ``image`` of the pair it was sent just before), ``prev_image``. No truth travels to a worker.
    """

    kind: Literal["pair"] = Field("pair", description="Document kind.")
    seq: int = Field(ge=0, description="Sequence number of the later frame (>= 1 in a run: seq 0 has no pair).")
    index: int = Field(description="The source's index of the later frame.")
    time_s: float = Field(description="Acquisition time of the later frame since uncaging, s.")
    wall_time: float = Field(description="Unix time the source produced the later frame, s.")
    prev_index: int = Field(description="The source's index of the earlier frame.")
    prev_time_s: float = Field(description="Acquisition time of the earlier frame, s.")
    use_predictor: bool = Field(
        False, description="Seed the PIV with this worker's field of pair seq - 1 (it was sent that pair just "
        "before); False for the first pair of a block, so results do not depend on how pairs were shared out."
    )
    chain_from: int | None = Field(
        None, ge=1, description="A pair re-sent mid-block: the first pair of its block; the 'chain' buffer holds "
        "frames chain_from - 1 .. seq - 2 and the worker recomputes pairs chain_from .. seq - 1 (the first "
        "without predictor) to seed this one exactly as in an uninterrupted run."
    )
    buffers: list[BufferSpec] = Field(description="'image', 'prev_image' unless the worker holds it, and 'chain' "
                                      "(frames, stacked) with chain_from.")


class ResultHeader(_Header):
    """The displacement field of one pair and its diagnostics (worker -> aggregator); no image travels back."""

    kind: Literal["result"] = Field("result", description="Document kind.")
    seq: int = Field(ge=0, description="Sequence number of the later frame.")
    index: int = Field(description="Source index of the later frame.")
    time_s: float = Field(description="Acquisition time of the later frame since uncaging, s.")
    wall_time: float = Field(description="Unix time the source produced the later frame, s.")
    worker: str = Field(description="Identity of the worker that computed it.")
    settings: dict[str, Any] = Field(default_factory=dict, description="PIV settings used (VectorField.settings).")
    timings_s: dict[str, float] = Field(default_factory=dict, description="Per-stage wall times, s.")
    nonfinite_px: int = Field(0, ge=0, description="Non-finite pixels in the two frames (zeroed for PIV).")
    blank: bool = Field(False, description="One of the two frames is constant (no texture to correlate).")
    error: str = Field("", description="Why the pair has no field ('' when it has one; then no buffers follow).")
    buffers: list[BufferSpec] = Field(
        default_factory=list, description="'x', 'y', 'u', 'v', 'valid', 'quality' (none when `error` is set)."
    )


class RunStop(_Header):
    """Last document of a run: why it ended and what was counted."""

    kind: Literal["run_stop"] = Field("run_stop", description="Document kind.")
    reason: str = Field(
        description="'completed' (every pair analysed), 'interrupted', 'worker_lost' (a pair was not analysed "
        "for want of workers), 'source_lost', 'source_error: ...' or similar."
    )
    wall_time: float = Field(description="Unix time the run stopped, s.")
    counts: dict[str, int] = Field(
        default_factory=dict,
        description="Counters: frames_sent (every frame sent to be recorded), pairs_dispatched, results (pairs "
        "analysed), resent_pairs, frames_unanalysed (the seqs of `unanalysed`), frames_alone (recorded without a "
        "field), and bad_* per reason.",
    )
    gaps: list[list[int]] = Field(
        default_factory=list, description="Missing sequence ranges [first, last] (inclusive); empty if none."
    )
    expected_seqs: int | None = Field(None, ge=0, description="Messages the aggregator should have: seq 0..n-1.")
    truth_meta: dict[str, Any] = Field(
        default_factory=dict,
        description="Run-level ground truth of a simulated source as it stands at the end (e.g. depin_time_s).",
    )
    unanalysed: list[list[int]] = Field(
        default_factory=list, description="Sequence ranges [first, last] whose pair no worker analysed (the source's "
        "word: their frames are recorded without a field, as `frames_alone`)."
    )
    stage_counts: dict[str, dict[str, int]] = Field(
        default_factory=dict, description="The counters of each stage by stage ('source', 'aggregator'); `counts` "
        "holds them merged (an aggregator counter the source also has as 'aggregator_<name>')."
    )
    analysis_summary: dict[str, float | None] = Field(
        default_factory=dict, description="Whole-run numbers of the analysis (offline stall and rise times, "
        "activity decay rates, t_relax); set by the aggregator."
    )
    uncaging: dict[str, Any] = Field(
        default_factory=dict, description="How t = 0 was set (method, frame, offset_s, note); set by the aggregator."
    )
    timings: dict[str, dict[str, float]] = Field(
        default_factory=dict, description="Per-pair stage times of the run's last 1000 pairs, s, by key (piv_s, "
        "queue_s, analysis_s, sinks_s, latency_s: frame read to metrics written, latency_steady_s: the same for the "
        "frames read once the aggregator had worked off the start-up backlog), each {p50, p95, mean, max, n}; "
        "set by the aggregator."
    )


class Heartbeat(_Header):
    """Sent every ``heartbeat_s`` so peers notice a dead one."""

    kind: Literal["heartbeat"] = Field("heartbeat", description="Document kind.")
    sender: str = Field(description="'source', 'aggregator' or the worker's identity.")
    wall_time: float = Field(description="Unix time of sending, s.")


class Ready(_Header):
    """Worker -> source: credit for more pairs, and the acknowledgement of a finished one."""

    kind: Literal["ready"] = Field("ready", description="Document kind.")
    worker: str = Field(description="The worker's identity.")
    credit: int = Field(ge=0, description="How many more pairs the worker can take.")
    done_seq: int | None = Field(None, description="Sequence number of the pair it just finished (ack).")


class Received(_Header):
    """Aggregator -> source: these sequence numbers have arrived (the end-to-end acknowledgement).

    A pair stays the source's responsibility until the aggregator has it: a
    worker that dies with results still queued in its socket has them re-sent.
    """

    kind: Literal["received"] = Field("received", description="Document kind.")
    seqs: list[int] = Field(description="Sequence numbers the aggregator has taken in since the last one.")


class Update(_Header):
    """Aggregator -> viewers (PUB, lossy): the metrics and events of one analysed pair."""

    kind: Literal["update"] = Field("update", description="Document kind.")
    seq: int = Field(ge=0, description="Sequence number of the pair's later frame.")
    index: int = Field(description="Source index of the later frame.")
    time_s: float = Field(description="Acquisition time since uncaging, s.")
    n_frames: int | None = Field(None, description="Frames the source announced (None: live).")
    metrics: dict[str, float | None] = Field(description="Scalar metrics of the pair (None where not finite).")
    events: list[str] = Field(default_factory=list, description="Kinds of the events detected at this pair.")


class EventDoc(_Header):
    """Aggregator -> viewers (PUB, lossy): one detected event, published when it is emitted."""

    kind: Literal["event"] = Field("event", description="Document kind.")
    event: str = Field(description="Event kind (stall_end, detachment, partial_slip, hourglass, local_rupture, ...).")
    frame: int = Field(description="Frame index at which it happened.")
    emitted_frame: int = Field(description="Frame at whose arrival it was emitted live (-1: unknown).")
    time_s: float = Field(description="Time of `frame` since uncaging, s.")
    confidence: float = Field(ge=0, le=1, description="Confidence in [0, 1] (docs/detection.md).")
    detail: str = Field("", description="Short human-readable reason (which wall, margins).")


Header = Annotated[
    RunStart | Descriptor | FrameHeader | PairHeader | ResultHeader | RunStop | Heartbeat | Ready | Received | Update
    | EventDoc,
    Field(discriminator="kind"),
]
HEADER_MODELS: tuple[type[_Header], ...] = (
    RunStart, Descriptor, FrameHeader, PairHeader, ResultHeader, RunStop, Heartbeat, Ready, Received, Update,
    EventDoc,
)  # fmt: skip
KINDS = tuple(m.model_fields["kind"].default for m in HEADER_MODELS)
_ADAPTER: TypeAdapter[Any] = TypeAdapter(Header)


@dataclass
class Message:
    """A decoded message: its header and its buffers by name (views into the received frames)."""

    header: Any
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        """The document kind (also the topic)."""
        return self.header.kind


def buffer_specs(arrays: Sequence[tuple[str, np.ndarray]], *, units: dict[str, str] | None = None) -> list[BufferSpec]:
    """Describe named arrays as `BufferSpec` entries for a header."""
    units = units or {}
    out = []
    for name, arr in arrays:
        dt = np.dtype(arr.dtype)
        if dt.name not in ALLOWED_DTYPES:
            raise ProtocolError(f"buffer '{name}' has dtype {dt} the wire does not carry: use one of {ALLOWED_DTYPES}")
        out.append(BufferSpec(name=name, dtype=dt.name, shape=list(arr.shape), units=units.get(name, "")))
    return out


def _wire_array(arr: np.ndarray) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.byteorder == ">" or not arr.flags.c_contiguous:
        arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
    return arr


def encode(header: _Header, arrays: Sequence[np.ndarray] = ()) -> list[Any]:
    """Encode a header and its buffers as the parts of one multipart message.

    Parameters
    ----------
    header : pydantic model
        One of the header models; if it has ``buffers``, they must describe ``arrays`` in order.
    arrays : sequence of numpy.ndarray
        The raw buffers; sent without copying when they are C-contiguous little-endian.

    Returns
    -------
    list
        ``[topic, header_json, buffer, ...]`` for ``socket.send_multipart(parts, copy=False)``.
    """
    specs = getattr(header, "buffers", [])
    if len(specs) != len(arrays):
        raise ProtocolError(f"{header.kind}: header lists {len(specs)} buffers but {len(arrays)} were given")
    parts: list[Any] = [header.kind.encode(), header.model_dump_json().encode()]
    for spec, arr in zip(specs, arrays, strict=True):
        arr = _wire_array(arr)
        if list(arr.shape) != spec.shape or arr.dtype.name != spec.dtype:
            raise ProtocolError(f"buffer '{spec.name}': array {arr.dtype}{arr.shape} disagrees with its spec")
        parts.append(arr.reshape(-1).view(np.uint8) if arr.size else b"")
    return parts


def _as_buffer(part: Any) -> memoryview:
    if hasattr(part, "buffer"):  # zmq.Frame
        return part.buffer
    return memoryview(part)


def _check_json_size(doc: Any, kind: str) -> None:
    """Refuse a parsed header that nests deeper than `MAX_JSON_DEPTH` or holds more than `MAX_JSON_NODES` values.

    Iterative, so the check itself cannot overflow the stack.
    """
    stack = [(doc, 1)]
    nodes = 0
    while stack:
        value, depth = stack.pop()
        nodes += 1
        if nodes > MAX_JSON_NODES:
            raise ProtocolError(f"{kind} header holds more than {MAX_JSON_NODES} values")
        if isinstance(value, dict):
            children = value.values()
        elif isinstance(value, list):
            children = value
        else:
            if isinstance(value, float) and not math.isfinite(value):
                raise ProtocolError(f"{kind} header holds a non-finite number ({value})")
            if isinstance(value, int) and not INT64_MIN <= value <= INT64_MAX:
                raise ProtocolError(f"{kind} header holds an integer outside int64 ({str(value)[:24]}...)")
            continue
        if depth >= MAX_JSON_DEPTH and children:
            raise ProtocolError(f"{kind} header nests deeper than {MAX_JSON_DEPTH} levels")
        stack.extend((child, depth + 1) for child in children)


def decode(parts: Sequence[Any]) -> Message:
    """Decode and check one multipart message.

    Parameters
    ----------
    parts : sequence of bytes or zmq.Frame
        As received with ``recv_multipart(copy=False)`` (or ``copy=True``).

    Returns
    -------
    Message
        The validated header and read-only array views on the buffers.

    Raises
    ------
    ProtocolError
        Naming what is wrong: parts, topic, JSON, schema_version, fields, buffers.
    """
    if len(parts) < 2:
        raise ProtocolError(f"message has {len(parts)} part(s), expected [topic, header, buffers...]")
    topic = bytes(_as_buffer(parts[0]))
    try:
        kind = topic.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError(f"topic {topic[:32]!r} is not ASCII") from None
    if kind not in KINDS:
        raise ProtocolError(f"unknown topic {topic[:32]!r}: expected one of {KINDS}")
    raw = _as_buffer(parts[1])
    if raw.nbytes > MAX_HEADER_BYTES:
        raise ProtocolError(f"{kind} header is {raw.nbytes} bytes, more than {MAX_HEADER_BYTES}")
    try:
        doc = json.loads(bytes(raw))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ProtocolError(f"{kind} header is not valid JSON: {err}") from None
    except RecursionError:
        raise ProtocolError(f"{kind} header nests deeper than {MAX_JSON_DEPTH} levels") from None
    except ValueError as err:  # e.g. an integer of more digits than Python converts
        raise ProtocolError(f"{kind} header has a value JSON cannot hold here: {str(err)[:120]}") from None
    if not isinstance(doc, dict):
        raise ProtocolError(f"{kind} header is a JSON {type(doc).__name__}, expected an object")
    _check_json_size(doc, kind)
    version = doc.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ProtocolError(f"{kind} header has unknown schema_version={version!r}: this build speaks {SCHEMA_VERSION}")
    if doc.get("kind") != kind:
        raise ProtocolError(f"topic {kind!r} disagrees with header kind={doc.get('kind')!r}")
    try:
        header = _ADAPTER.validate_python(doc)
    except ValidationError as err:
        first = err.errors()[0]
        loc = ".".join(str(p) for p in first["loc"][1:]) or "header"
        raise ProtocolError(f"{kind} header field '{loc}': {first['msg']}") from None
    except (ValueError, TypeError, OverflowError, RecursionError) as err:
        raise ProtocolError(f"{kind} header rejected: {type(err).__name__}: {str(err)[:120]}") from None
    specs = getattr(header, "buffers", [])
    if len(specs) != len(parts) - 2:
        raise ProtocolError(f"{kind} header lists {len(specs)} buffers but {len(parts) - 2} followed")
    arrays: dict[str, np.ndarray] = {}
    for spec, part in zip(specs, parts[2:], strict=True):
        buf = _as_buffer(part)
        dt = np.dtype(spec.dtype).newbyteorder("<")
        expected = math.prod(spec.shape) * dt.itemsize  # exact Python ints: no int64 wrap-around
        if buf.nbytes != expected:
            raise ProtocolError(
                f"{kind} buffer '{spec.name}' has {buf.nbytes} bytes but dtype {spec.dtype} shape {spec.shape} "
                f"needs {expected}"
            )
        arr = np.frombuffer(buf, dtype=dt).reshape(spec.shape) if expected else np.zeros(spec.shape, dt)
        arrays[spec.name] = arr
    return Message(header=header, arrays=arrays)


def json_scalars(d: dict[str, Any]) -> tuple[dict[str, Any], list[tuple[str, np.ndarray]]]:
    """Split a truth dict into JSON scalars and arrays (which travel as buffers).

    Numpy scalars become Python numbers; arrays (and lists of numbers) become
    ``('truth.<key>', array)`` pairs.
    """
    scalars: dict[str, Any] = {}
    arrays: list[tuple[str, np.ndarray]] = []
    for key, value in d.items():
        if isinstance(value, np.ndarray) and value.ndim > 0:
            arrays.append((f"truth.{key}", value))
        elif isinstance(value, np.generic):
            scalars[key] = value.item()
        elif isinstance(value, (bool, int, float, str)) or value is None:
            scalars[key] = value
        else:
            arrays.append((f"truth.{key}", np.asarray(value)))
    return scalars, arrays


def truth_from(message: Message) -> dict[str, Any]:
    """Reassemble the truth dict of a decoded frame, pair or result."""
    truth = dict(message.header.truth)
    for name, arr in message.arrays.items():
        if name.startswith("truth."):
            truth[name[len("truth."):]] = arr
    return truth


def json_schemas() -> dict[str, dict[str, Any]]:
    """The JSON Schema of every header model, by document kind."""
    return {m.model_fields["kind"].default: m.model_json_schema() for m in HEADER_MODELS}
