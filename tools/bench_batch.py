"""Wall time of ``gelstream batch`` on a LocalCluster against the same recordings replayed one after another.

Writes ``--recordings`` synthetic single-channel ImageJ TIFFs (a free gel contracting, ``--frames`` frames
of ``--size``² px, one seed each), then in one run, each as the user would type it:

- ``sequential``: ``gelstream replay REC --out ... --max-speed`` for each recording, one after another;
- ``batch W``: ``gelstream batch REC... --out ... --workers W`` for each W in ``--workers`` (a fresh local
  cluster each time; its start-up is in the wall time);

``--repeat`` rounds, the order reversed every other round (the load of a shared machine drifts), medians shown.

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


def _sequential(paths: list[Path], dest: Path, *, timeout_s: float) -> dict[str, Any]:
    each = [_gelstream("replay", str(p), "--out", str(dest / p.stem), "--max-speed", timeout_s=timeout_s)
            for p in paths]
    return {"mode": "sequential replays", "workers": 1, "wall_s": float(sum(each)), "per_recording_s": each}


def _batch(paths: list[Path], dest: Path, *, workers: int, timeout_s: float) -> dict[str, Any]:
    wall = _gelstream("batch", *map(str, paths), "--out", str(dest), "--workers", str(workers), "--no-progress",
                      timeout_s=timeout_s)
    index = json.loads(next(dest.glob("batch-*.json")).read_text())
    if any(r["status"] != "completed" for r in index["recordings"]):
        raise RuntimeError(f"batch with {workers} workers: not every recording completed: {index['recordings']}")
    return {"mode": f"batch, {workers} worker(s)", "workers": workers, "wall_s": wall,
            "per_recording_s": [r["wall_s"] for r in index["recordings"]], "batch_inner_s": index["wall_s"]}


def measure(paths: list[Path], out: Path, *, workers: list[int], timeout_s: float,
            repeat: int = 2) -> list[dict[str, Any]]:
    """Sequential replays and one batch per worker count, ``repeat`` rounds in alternating order (A B C,
    C B A, ...) so a machine whose load drifts favours no mode; returns one row per mode (medians)."""
    modes: list[Any] = ["seq", *workers]
    runs: dict[Any, list[dict[str, Any]]] = {m: [] for m in modes}
    for k in range(repeat):
        for m in (modes if k % 2 == 0 else modes[::-1]):
            dest = out / f"r{k}-{m}"
            runs[m].append(_sequential(paths, dest, timeout_s=timeout_s) if m == "seq"
                           else _batch(paths, dest, workers=m, timeout_s=timeout_s))
    seq = float(np.median([r["wall_s"] for r in runs["seq"]]))
    rows = []
    for m in modes:
        row = dict(runs[m][0])
        row["wall_s"] = float(np.median([r["wall_s"] for r in runs[m]]))
        row["wall_s_each"] = [r["wall_s"] for r in runs[m]]
        row["per_recording_s"] = [x for r in runs[m] for x in r["per_recording_s"]]
        row["speedup"] = seq / row["wall_s"]
        rows.append(row)
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    """Rows as text."""
    head = f"{'mode':<22} {'wall s':>8} {'each run s':>16} {'speed-up':>9} {'per recording s (median)':>25}"
    lines = [head, "-" * len(head)]
    for r in rows:
        each = " / ".join(f"{w:.1f}" for w in r["wall_s_each"])
        lines.append(f"{r['mode']:<22} {r['wall_s']:>8.1f} {each:>16} {r['speedup']:>9.2f} "
                     f"{float(np.median(r['per_recording_s'])):>25.1f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Write the recordings, measure, print (and write) the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recordings", type=int, default=4, help="recordings (default 4)")
    parser.add_argument("--frames", type=int, default=60, help="frames per recording (default 60)")
    parser.add_argument("--size", type=int, default=256, help="frame side, px (default 256)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="batch worker counts to try")
    parser.add_argument("--repeat", type=int, default=2, help="rounds, in alternating order; medians shown")
    parser.add_argument("--timeout-s", type=float, default=900, help="limit of each command, s")
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    args = parser.parse_args(argv)
    folder = Path(tempfile.mkdtemp(prefix="gs-bench-batch-"))
    try:
        (folder / "rec").mkdir()
        paths = write_recordings(folder / "rec", n=args.recordings, frames=args.frames, size=args.size)
        load = os.getloadavg()
        rows = measure(paths, folder / "out", workers=args.workers, timeout_s=args.timeout_s, repeat=args.repeat)
        load_after = os.getloadavg()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(f"batch vs sequential replays: {args.recordings} recordings of {args.frames} frames of {args.size}² u16, "
          f"{os.cpu_count()} cores, {args.repeat} rounds in alternating order (medians), load average before "
          f"{load[0]:.1f}, after {load_after[0]:.1f}")
    print(table(rows))
    if args.json is not None:
        args.json.write_text(json.dumps({"recordings": args.recordings, "frames": args.frames, "size": args.size,
                                         "cores": os.cpu_count(), "platform": platform.platform(),
                                         "loadavg_before": load, "loadavg_after": load_after, "rows": rows},
                                        indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
