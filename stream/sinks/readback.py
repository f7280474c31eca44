"""Read ``run.h5`` and ``run.rrd`` back (tests, report, quick checks)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gelstream.errors import InputError


def open_live(path: str | Path, *, timeout_s: float = 10.0) -> h5py.File:
    """Open ``run.h5`` for reading at any moment: during a run, after it, or after its writer was killed.

    Opens in SWMR read mode (the writer enters SWMR mode as it creates the file).
    Call ``ds.refresh()`` on a dataset to see the rows added since; the PIV, map
    and truth datasets appear with the first pair (reopen to see them if you
    opened before it). Never open a live file without SWMR, and never run
    ``h5clear`` on it while the run goes.

    Parameters
    ----------
    path : str or Path
        The ``run.h5``.
    timeout_s : float
        How long to wait for the file to appear (the run is starting), s.

    Returns
    -------
    h5py.File
        Read-only, SWMR; use it as a context manager.

    Raises
    ------
    InputError
        The file did not appear within ``timeout_s``, or it is not HDF5.

    Examples
    --------
    >>> with open_live("out/run.h5") as f:  # doctest: +SKIP
    ...     q = f["metrics/q_abs"]
    ...     q.refresh(); print(q[-1])
    """
    path = Path(path)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return h5py.File(path, "r", libver="latest", swmr=True)
        except FileNotFoundError:
            reason = "does not exist (yet)"
        except BlockingIOError:
            reason = "is being created"  # the writer has it open and has not yet entered SWMR mode
        except OSError as err:
            raise InputError(f"{path} is not readable HDF5 ({err}): give the run.h5 of a gelstream run") from None
        if time.monotonic() >= deadline:
            raise InputError(f"{path} {reason} after {timeout_s:g} s: check the run's --out folder")
        time.sleep(0.05)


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
            if isinstance(value, str) and key in ("scene", "versions", "run_stop", "sink_counts", "piv_settings",
                                                  "piv_settings_used", "resume_history"):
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
