"""What recording one frame in run.h5's ``/frames/image`` costs the writer: HDF5's filters vs a chunk deflated here.

Each frame (bench_live's contracting photograph, uint16) is appended to a dataset of one frame per chunk
and flushed, as `Hdf5Sink.write_frame` does, by:

- ``hdf5 gzip1``: HDF5's shuffle + deflate level 1 filters (what run.h5 did before);
- ``direct zlib1`` / ``direct isal2``: numpy's byte shuffle + Python's zlib level 1 / python-isal level 2,
  then ``write_direct_chunk`` into the same gzip-1 + shuffle dataset (`stream/sinks/frame_chunk.py`);
- ``hdf5 lzf`` and ``none`` for reference.

``deflate ms`` is the chunk's making alone (what the aggregator's thread does), ``write ms`` the whole
append + flush on the writer's thread. Timings: run it under the shared lock::

    flock /work/notes/heavy.lock timeout 300 .venv/bin/python -m gelstream.tools.bench_frame_write --sizes 512 2048
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import zlib
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gelstream.stream.sinks.frame_chunk import shuffled, write_chunk


def _chunk_makers() -> dict[str, Any]:
    makers: dict[str, Any] = {"direct zlib1": lambda img: zlib.compress(shuffled(img), 1)}
    try:
        from isal import isal_zlib

        makers["direct isal2"] = lambda img: isal_zlib.compress(shuffled(img), 2)
    except ImportError:
        pass
    return makers


FILTERS = {"hdf5 gzip1": {"compression": "gzip", "compression_opts": 1, "shuffle": True},
           "hdf5 lzf": {"compression": "lzf", "shuffle": True}, "none": {}}  # fmt: skip


def bench_size(size: int, n_frames: int, folder: Path) -> list[dict[str, Any]]:
    """One row per way of writing ``n_frames`` frames of ``size``²: median ms per frame, compression ratio."""
    from gelstream.tools.bench_live import contraction_stack

    stack = contraction_stack(size, n_frames)
    rows = []
    ways: dict[str, tuple[dict[str, Any], Any]] = {k: (v, None) for k, v in FILTERS.items()}
    ways.update({k: (FILTERS["hdf5 gzip1"], fn) for k, fn in _chunk_makers().items()})
    for name, (filters, make) in ways.items():
        path = folder / f"{size}-{name.replace(' ', '_')}.h5"
        deflate, write = [], []
        with h5py.File(path, "w", libver=("v110", "v110")) as f:
            ds = f.create_dataset("image", (0, size, size), maxshape=(None, size, size), chunks=(1, size, size),
                                  dtype=stack.dtype, **filters)  # fmt: skip
            for i, img in enumerate(stack):
                t0 = time.perf_counter()
                chunk = make(img) if make is not None else None
                t1 = time.perf_counter()
                ds.resize(i + 1, axis=0)
                if chunk is None:
                    ds[i] = img
                else:
                    write_chunk(ds, i, chunk)
                f.flush()
                t2 = time.perf_counter()
                deflate.append(t1 - t0)
                write.append(t2 - t0)
        with h5py.File(path, "r") as f:
            assert np.array_equal(f["image"][()], stack), name  # read back through HDF5's filters
            stored = sum(f["image"].id.get_chunk_info(i).size for i in range(n_frames))
        rows.append({"size": size, "way": name, "deflate_ms": 1e3 * float(np.median(deflate)) if make else None,
                     "write_ms": 1e3 * float(np.median(write)), "ratio": stack.nbytes / stored})  # fmt: skip
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    """The rows as a markdown table."""
    lines = ["| size | way | deflate ms | write + flush ms | x raw |", "|---:|---|---:|---:|---:|"]
    for r in rows:
        d = "" if r["deflate_ms"] is None else f"{r['deflate_ms']:.2f}"
        lines.append(f"| {r['size']} | {r['way']} | {d} | {r['write_ms']:.2f} | {r['ratio']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: ``--sizes``, ``--frames``, ``--json``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 2048])
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory(prefix="gs-bfw-") as d:
        for size in a.sizes:
            rows += bench_size(size, a.frames, Path(d))
    print(markdown(rows))
    if a.json:
        a.json.write_text(json.dumps({"rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
