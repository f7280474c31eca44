"""Read ``run.h5`` and ``run.rrd`` back (tests, report, quick checks)."""

from __future__ import annotations

import json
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
            **{k: f[f"frames/{k}"][:] for k in ("uncaging_signal", "uncaging_signal_index") if f"frames/{k}" in f},
        }
        for group in ("piv", "metrics", "maps", "truth", "offline"):
            out[group] = {k: v[()] for k, v in f[group].items()} if group in f else {}
        out["truth_attrs"] = dict(f["truth"].attrs) if "truth" in f else {}
        out["events"] = [
            {
                "kind": row["kind"].decode(),
                "frame": int(row["frame"]),
                "emitted_frame": int(row["emitted_frame"]) if "emitted_frame" in row.dtype.names else -1,
                "time_s": float(row["time_s"]),
                "confidence": float(row["confidence"]),
                "detail": row["detail"].decode(),
            }
            for row in f["events"][:]
        ]
    return out


def read_rrd(path: str | Path) -> dict[str, Any]:
    """Summarise ``run.rrd`` (see `gelstream.stream.sinks.rerun_sink.read_rrd`; rerun is imported only there)."""
    from gelstream.stream.sinks.rerun_sink import read_rrd as _read_rrd

    return _read_rrd(path)
