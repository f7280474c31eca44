"""The one codec: frames, pairs, fields and events to multipart parts and back.

Every stage encodes and decodes through these functions; `stream.messages` holds the header
models and the total, counted `decode` underneath (any bytes give a `Message` or a
`ProtocolError`). The functions here add what a header alone cannot check: a result's field
arrays agree with its grid, a pair has the images it needs.

=================  =========================  ==========================  =======================
document           from -> to                 encode                      decode
=================  =========================  ==========================  =======================
``frame``          source -> aggregator       `frame_parts`               `frame_from`
``pair``           source -> one worker       `pair_parts`                `pair_from`
``result``         worker -> aggregator       `field_parts`               `field_from`
``event``          aggregator -> viewers      `event_parts`               `event_from`
buffer-less docs   any                        `doc_parts`                 ``decode(...).header``
=================  =========================  ==========================  =======================
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gelstream.analysis.events import Event
from gelstream.analysis.vectorfield import VectorField
from gelstream.contract.frame import Frame
from gelstream.errors import ProtocolError

from .messages import (
    EventDoc,
    FrameHeader,
    Message,
    PairHeader,
    ResultHeader,
    buffer_specs,
    encode,
    json_scalars,
    truth_from,
)

FIELD_KEYS = ("x", "y", "u", "v", "valid", "quality")
"""The buffers of a result with a field, in order."""
FIELD_UNITS = {"x": "px", "y": "px", "u": "px/frame", "v": "px/frame"}


class CodecError(ProtocolError):
    """A message that decodes but breaks a rule of its kind; ``key`` is its run-stop counter."""

    def __init__(self, text: str, *, key: str) -> None:
        super().__init__(text)
        self.key = key


@dataclass(frozen=True)
class Pair:
    """A decoded ``pair``: frames (seq - 1, seq); ``prev_image`` is None when the worker holds it already."""

    seq: int
    index: int
    time_s: float
    wall_time: float
    prev_index: int
    prev_time_s: float
    image: np.ndarray
    prev_image: np.ndarray | None
    use_predictor: bool = False
    chain: np.ndarray | None = None  # (seq - chain_from, rows, cols): frames chain_from - 1 .. seq - 2
    chain_from: int | None = None


@dataclass(frozen=True)
class FieldResult:
    """A decoded ``result``: the field of pair ``seq`` (None with ``error``) and the worker's diagnostics."""

    seq: int
    index: int
    time_s: float
    wall_time: float
    worker: str
    field: VectorField | None
    timings_s: dict[str, float] = field(default_factory=dict)
    nonfinite_px: int = 0
    blank: bool = False
    error: str = ""

    @property
    def settings(self) -> dict[str, Any]:
        """The PIV settings the worker used (empty without a field)."""
        return dict(self.field.settings) if self.field is not None else {}


def payload_nbytes(parts: list[Any]) -> int:
    """Bytes of a message's buffers (its parts after topic and header): what the wire counters add up."""
    return sum(memoryview(p).nbytes if not hasattr(p, "buffer") else p.buffer.nbytes for p in parts[2:])


def doc_parts(doc: Any) -> list[Any]:
    """The parts of a document without buffers (run_start, run_stop, ready, received, heartbeat, update)."""
    return encode(doc)


# --- frames ---------------------------------------------------------------------------------------
def frame_parts(run_id: str, seq: int, frame: Frame, *, uncaging_signal: float | None = None,
                reason: str = "") -> list[Any]:
    """Encode a frame (its image and its truth, scalars in the header, arrays as ``truth.<key>`` buffers).

    ``uncaging_signal`` overrides the frame's own (the source computes it when the frame has none).
    """
    scalars, truth_arrays = json_scalars(frame.truth)
    named = [("image", frame.image), *truth_arrays]
    signal = uncaging_signal if uncaging_signal is not None else frame.uncaging_signal
    header = FrameHeader(
        run_id=run_id, seq=seq, index=frame.index, time_s=frame.time_s, wall_time=frame.wall_time or time.time(),
        truth=scalars, reason=reason, buffers=buffer_specs(named), uncaging_signal=signal,
    )
    return encode(header, [a for _, a in named])


def frame_from(msg: Message) -> tuple[int, Frame]:
    """The seq and the `Frame` of a decoded ``frame`` message (image and truth arrays are read-only views)."""
    h: FrameHeader = msg.header
    if "image" not in msg.arrays:
        raise CodecError(f"frame seq={h.seq} has no 'image' buffer", key="bad_frame_shape")
    return h.seq, Frame(index=h.index, time_s=h.time_s, image=msg.arrays["image"], wall_time=h.wall_time,
                        truth=truth_from(msg), uncaging_signal=h.uncaging_signal)


# --- pairs ----------------------------------------------------------------------------------------
def pair_parts(run_id: str, seq: int, prev: Frame, cur: Frame, *, send_prev: bool = True,
               use_predictor: bool = False, chain: tuple[Frame, ...] = (), chain_from: int | None = None) -> list[Any]:
    """Encode the pair (prev, cur) as seq; without ``send_prev`` the worker must hold ``prev``'s image.

    ``chain`` (frames ``chain_from - 1 .. seq - 2``) goes with a pair re-sent mid-block: the worker recomputes
    the block's pairs before it to seed this one (`Pair.chain`).
    """
    named = [("image", cur.image), *([("prev_image", prev.image)] if send_prev else [])]
    if chain:
        named.append(("chain", np.stack([f.image for f in chain])))
    header = PairHeader(
        run_id=run_id, seq=seq, index=cur.index, time_s=cur.time_s, wall_time=cur.wall_time or time.time(),
        prev_index=prev.index, prev_time_s=prev.time_s, use_predictor=use_predictor, buffers=buffer_specs(named),
        chain_from=chain_from if chain else None,
    )
    return encode(header, [a for _, a in named])


def pair_from(msg: Message) -> Pair:
    """The `Pair` of a decoded ``pair`` message (``prev_image`` None when it did not travel)."""
    h: PairHeader = msg.header
    image, prev = msg.arrays.get("image"), msg.arrays.get("prev_image")
    if image is None or image.ndim != 2:
        raise CodecError(f"pair seq={h.seq} has no 2-D 'image' buffer", key="bad_pair_buffers")
    if prev is not None and prev.ndim != 2:
        raise CodecError(f"pair seq={h.seq}: 'prev_image' is not 2-D", key="bad_pair_buffers")
    chain = msg.arrays.get("chain")
    if (chain is None) != (h.chain_from is None):
        raise CodecError(f"pair seq={h.seq}: 'chain' and chain_from come together", key="bad_pair_buffers")
    if chain is not None and (prev is None or h.chain_from >= h.seq or chain.ndim != 3
                              or chain.shape != (h.seq - h.chain_from, *image.shape) or chain.dtype != image.dtype):
        raise CodecError(f"pair seq={h.seq}: 'chain' {chain.dtype}{chain.shape} is not frames {h.chain_from - 1}.."
                         f"{h.seq - 2} of {image.dtype}{image.shape} (with prev_image)", key="bad_pair_buffers")
    return Pair(seq=h.seq, index=h.index, time_s=h.time_s, wall_time=h.wall_time, prev_index=h.prev_index,
                prev_time_s=h.prev_time_s, image=image, prev_image=prev, use_predictor=h.use_predictor,
                chain=chain, chain_from=h.chain_from)


# --- fields ---------------------------------------------------------------------------------------
def _json_settings(settings: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in settings.items():
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, (str, int, float, bool)) or v is None:
            out[k] = v
        elif isinstance(v, (list, tuple)) and all(isinstance(x, (str, int, float, bool)) for x in v):
            out[k] = list(v)
    return out


def field_parts(run_id: str, pair: Pair, fld: VectorField | None, *, worker: str,
                timings_s: dict[str, float] | None = None, nonfinite_px: int = 0, blank: bool = False,
                error: str = "") -> list[Any]:
    """Encode the worker's answer to ``pair``: its field (float32 x, y, u, v, quality; bool valid) or an error."""
    if (fld is None) == (not error):
        raise ProtocolError("a result has either a field or an error, not both nor neither")
    named: list[tuple[str, np.ndarray]] = []
    settings: dict[str, Any] = {}
    if fld is not None:
        named = [(k, np.asarray(getattr(fld, k), bool if k == "valid" else np.float32)) for k in FIELD_KEYS]
        settings = _json_settings(fld.settings)
    header = ResultHeader(
        run_id=run_id, seq=pair.seq, index=pair.index, time_s=pair.time_s, wall_time=pair.wall_time, worker=worker,
        settings=settings, timings_s=dict(timings_s or {}), nonfinite_px=nonfinite_px, blank=blank, error=error,
        buffers=buffer_specs(named, units=FIELD_UNITS),
    )
    return encode(header, [a for _, a in named])


def field_from(msg: Message) -> FieldResult:
    """The `FieldResult` of a decoded ``result``; a field whose arrays disagree with its grid is a `CodecError`."""
    h: ResultHeader = msg.header
    a = msg.arrays
    fld = None
    if not h.error:
        if any(k not in a for k in FIELD_KEYS):
            raise CodecError(f"result seq={h.seq} lacks one of {FIELD_KEYS}", key="bad_result_buffers")
        if a["x"].ndim != 1 or a["y"].ndim != 1:
            raise CodecError(f"result seq={h.seq}: x and y are not 1-D axes", key="bad_result_buffers")
        grid = (a["y"].size, a["x"].size)
        if any(a[k].shape != grid for k in ("u", "v", "valid", "quality")):
            raise CodecError(f"result seq={h.seq}: field arrays disagree with grid {grid}", key="bad_result_buffers")
        fld = VectorField(x=np.array(a["x"], np.float32), y=np.array(a["y"], np.float32),
                          u=np.array(a["u"], np.float32), v=np.array(a["v"], np.float32),
                          valid=np.array(a["valid"], bool), quality=np.array(a["quality"], np.float32),
                          settings=dict(h.settings))
    return FieldResult(seq=h.seq, index=h.index, time_s=h.time_s, wall_time=h.wall_time, worker=h.worker, field=fld,
                       timings_s=dict(h.timings_s), nonfinite_px=h.nonfinite_px, blank=h.blank, error=h.error)


# --- events ---------------------------------------------------------------------------------------
def event_doc(run_id: str, ev: Event) -> EventDoc:
    """The ``event`` document of a detected event (confidence clipped to [0, 1], emitted_frame -1 if unknown)."""
    emitted = -1 if ev.emitted_frame is None else int(ev.emitted_frame)
    return EventDoc(run_id=run_id, event=ev.kind, frame=int(ev.frame), emitted_frame=emitted,
                    time_s=float(ev.time_s), confidence=float(np.clip(ev.confidence, 0.0, 1.0)), detail=ev.detail)


def event_parts(run_id: str, ev: Event) -> list[Any]:
    """Encode a detected event as an ``event`` document."""
    return encode(event_doc(run_id, ev))


def event_from(msg: Message) -> Event:
    """The `Event` of a decoded ``event`` document."""
    h: EventDoc = msg.header
    return Event(h.event, h.frame, h.time_s, h.confidence, h.detail,
                 emitted_frame=None if h.emitted_frame < 0 else h.emitted_frame)


__all__ = [
    "FIELD_KEYS", "CodecError", "FieldResult", "Pair", "doc_parts", "event_doc", "event_from", "event_parts",
    "field_from", "field_parts", "frame_from", "frame_parts", "pair_from", "pair_parts", "payload_nbytes",
]
