"""Wall time of ``gelstream batch`` on a LocalCluster against the same recordings replayed one after another.

Writes ``--recordings`` synthetic single-channel ImageJ TIFFs (a free gel contracting, ``--frames`` frames
of ``--size``² px, one seed each), then in one run, each as the user would type it:

- ``sequential``: ``gelstream replay REC --out ... --max-speed`` for each recording, one after another;
- ``batch W``: ``gelstream batch REC... --out ... --workers W`` for each W in ``--workers`` (a fresh local
  cluster each time; its start-up is in the wall time).

Every mode writes run.h5 + run.rrd of every recording; the table gives the wall time, the speed-up against
the sequential replays and the per-recording time inside the batch (from its batch-*.json).

    flock /tmp/gelstream-bench.lock python -m gelstream.tools.bench_batch [--recordings 4] [--workers 1 2]
        [--frames 60] [--size 256] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def write_recordings(folder: Path, *, n: int, frames: int, size: int) -> list[Path]:
    """``n`` single-channel ImageJ TIFFs (TYX, 2 s interval) of a synthetic free gel, seeds 100.."""
    import tifffile

    from gelstream.acquisition.synthetic import SyntheticSource
    from gelstream.stream.scene import SyntheticSourceConfig

    paths = []
    for i in range(n):
        cfg = SyntheticSourceConfig(kind="synthetic", motion="free", n_frames=frames, height_px=size, width_px=size,
                                    seed=100 + i, gel_width_px=int(size * 0.8), gel_height_px=int(size * 0.8),
                                    strain_rate_per_frame=0.01)
        stack = np.stack([f.image for f in SyntheticSource(cfg, interval_s=2.0)])
        p = folder / f"rec{i}.tif"
        tifffile.imwrite(p, stack, imagej=True, metadata={"axes": "TYX", "finterval": 2.0})
        paths.append(p)
    return paths


def _gelstream(*args: str, timeout_s: float) -> float:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "gelstream", *args], capture_output=True, text=True,
                          timeout=timeout_s, stdin=subprocess.DEVNULL)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"gelstream {' '.join(args[:2])} failed ({proc.returncode}): {proc.stderr[-800:]}")
    return wall


def measure(paths: list[Path], out: Path, *, workers: list[int], timeout_s: float) -> list[dict[str, Any]]:
    """Sequential replays, then one batch per worker count; returns the table's rows."""
    rows = []
    seq_each = [_gelstream("replay", str(p), "--out", str(out / "seq" / p.stem), "--max-speed",
                           timeout_s=timeout_s) for p in paths]
    seq = float(sum(seq_each))
    rows.append({"mode": "sequential replays", "workers": 1, "wall_s": seq, "speedup": 1.0,
                 "per_recording_s": seq_each})
    for w in workers:
        dest = out / f"batch{w}"
        wall = _gelstream("batch", *map(str, paths), "--out", str(dest), "--workers", str(w), "--no-progress",
                          timeout_s=timeout_s)
        index = json.loads(next(dest.glob("batch-*.json")).read_text())
        per = [r["wall_s"] for r in index["recordings"]]
        if any(r["status"] != "completed" for r in index["recordings"]):
            raise RuntimeError(f"batch with {w} workers: not every recording completed: {index['recordings']}")
        rows.append({"mode": f"batch, {w} worker(s)", "workers": w, "wall_s": wall, "speedup": seq / wall,
                     "per_recording_s": per, "batch_inner_s": index["wall_s"]})
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    """Rows as text."""
    head = f"{'mode':<22} {'wall s':>8} {'speed-up':>9} {'per recording s (median)':>25}"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['mode']:<22} {r['wall_s']:>8.1f} {r['speedup']:>9.2f} "
                     f"{float(np.median(r['per_recording_s'])):>25.1f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Write the recordings, measure, print (and write) the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recordings", type=int, default=4, help="recordings (default 4)")
    parser.add_argument("--frames", type=int, default=60, help="frames per recording (default 60)")
    parser.add_argument("--size", type=int, default=256, help="frame side, px (default 256)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="batch worker counts to try")
    parser.add_argument("--timeout-s", type=float, default=900, help="limit of each command, s")
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    args = parser.parse_args(argv)
    folder = Path(tempfile.mkdtemp(prefix="gs-bench-batch-"))
    try:
        (folder / "rec").mkdir()
        paths = write_recordings(folder / "rec", n=args.recordings, frames=args.frames, size=args.size)
        load = os.getloadavg()
        rows = measure(paths, folder / "out", workers=args.workers, timeout_s=args.timeout_s)
        load_after = os.getloadavg()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(f"batch vs sequential replays: {args.recordings} recordings of {args.frames} frames of {args.size}² u16, "
          f"{os.cpu_count()} cores, load average before {load[0]:.1f}, after {load_after[0]:.1f}")
    print(table(rows))
    if args.json is not None:
        args.json.write_text(json.dumps({"recordings": args.recordings, "frames": args.frames, "size": args.size,
                                         "cores": os.cpu_count(), "platform": platform.platform(),
                                         "loadavg_before": load, "loadavg_after": load_after, "rows": rows},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
