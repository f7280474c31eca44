"""Read ``run.h5`` and ``run.rrd`` back (tests, report, quick checks)."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import h5py
import numpy as np


def read_h5(path: str | Path, *, swmr: bool = False) -> dict[str, Any]:
    """Everything in ``run.h5`` except the raw frames, as plain arrays and dicts.

    A file whose writer was killed (still flagged open for writing) is opened
    in SWMR read mode, which HDF5 allows; everything flushed is there.

    Returns
    -------
    dict
        ``attrs`` (JSON attributes decoded), ``frames`` (index, time_s, and
        ``n_images``), ``piv``, ``metrics``, ``maps``, ``truth`` (arrays, plus
        ``truth_attrs``), ``events`` (list of dicts).
    """
    out: dict[str, Any] = {}
    try:
        f = h5py.File(path, "r", libver="latest", swmr=swmr)
    except OSError as err:
        if swmr or "already open for write" not in str(err):
            raise
        f = h5py.File(path, "r", libver="latest", swmr=True)  # the writer died: its consistency flag is still set
    with f:
        attrs: dict[str, Any] = {}
        for key, value in f.attrs.items():
            if isinstance(value, str) and key in ("scene", "versions", "run_stop", "sink_counts"):
                attrs[key] = json.loads(value)
            else:
                attrs[key] = value.item() if isinstance(value, np.generic) else value
        out["attrs"] = attrs
        out["frames"] = {
            "index": f["frames/index"][:],
            "time_s": f["frames/time_s"][:],
            "n_images": f["frames/image"].shape[0] if "frames/image" in f else 0,
        }
        for group in ("piv", "metrics", "maps", "truth"):
            out[group] = {k: v[()] for k, v in f[group].items()} if group in f else {}
        out["truth_attrs"] = dict(f["truth"].attrs) if "truth" in f else {}
        out["events"] = [
            {
                "kind": row["kind"].decode(),
                "frame": int(row["frame"]),
                "time_s": float(row["time_s"]),
                "confidence": float(row["confidence"]),
                "detail": row["detail"].decode(),
            }
            for row in f["events"][:]
        ]
    return out


def read_rrd(path: str | Path) -> dict[str, Any]:
    """Summarise ``run.rrd``: rows per entity, the scalar series, the text log.

    Returns
    -------
    dict
        ``recording_id``, ``rows`` (entity path -> number of rows),
        ``scalars`` (entity path -> {frame: value}), ``text`` (entity path ->
        list of texts), ``timelines`` (entity path -> timeline names).
    """
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    recs = reader.recordings()
    rows: dict[str, int] = defaultdict(int)
    scalars: dict[str, dict[int, float]] = defaultdict(dict)
    text: dict[str, list[str]] = defaultdict(list)
    timelines: dict[str, set[str]] = defaultdict(set)
    image_shapes: dict[str, list[tuple[int, int]]] = defaultdict(list)
    durations: dict[str, dict[int, float]] = defaultdict(dict)
    for chunk in reader.stream():
        path_ = chunk.entity_path
        rows[path_] += chunk.num_rows
        timelines[path_].update(chunk.timeline_names)
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "Scalars:scalars" in names and "frame" in names:
            frames = batch.column("frame").to_pylist()
            values = batch.column("Scalars:scalars").to_pylist()
            for fr, val in zip(frames, values, strict=True):
                scalars[path_][int(fr)] = float(val[0]) if val else float("nan")
        if "Image:format" in names:
            for fmt in batch.column("Image:format").to_pylist():
                if fmt:
                    image_shapes[path_].append((int(fmt[0]["height"]), int(fmt[0]["width"])))
        if "time_since_uncaging" in names and "frame" in names:
            for fr, dt in zip(
                batch.column("frame").to_pylist(), batch.column("time_since_uncaging").to_pylist(), strict=True
            ):
                if fr is not None and dt is not None:
                    durations[path_][int(fr)] = dt.total_seconds()
        if "TextLog:text" in names:
            text[path_].extend(
                str(t[0]) if isinstance(t, list) else str(t) for t in batch.column("TextLog:text").to_pylist()
            )
    return {
        "recording_id": recs[0].recording_id if recs else None,
        "rows": dict(rows),
        "scalars": {k: dict(sorted(v.items())) for k, v in scalars.items()},
        "text": dict(text),
        "timelines": {k: sorted(v) for k, v in timelines.items()},
        "image_shapes": dict(image_shapes),
        "time_since_uncaging_s": {k: dict(sorted(v.items())) for k, v in durations.items()},
        "n_blueprints": len(reader.blueprints()),
    }
