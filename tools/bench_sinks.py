"""Cost of the sinks per frame pair: run.h5 (raw frame lzf + PIV + metrics, flushed) and run.rrd.

Usage::

    flock /tmp/gelstream-bench.lock .venv/bin/python tools/bench_sinks.py [--frames N] [--json OUT.json]

Prints a table: per-pair time (median, p95) and MiB written per pair, for
512² and 2048² uint16 frames, each sink alone and both, measured in one run.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from gelstream.analysis.vectorfield import VectorField
from gelstream.stream.frame import Frame
from gelstream.stream.results import PairResult
from gelstream.stream.scene import scene_from_dict
from gelstream.stream.sinks import open_sinks


def _frames(side: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Camera-like uint16 frames: a blurred texture plus noise (random integers would not compress)."""
    out = []
    for _ in range(4):
        tex = cv2.GaussianBlur(rng.standard_normal((side, side)).astype(np.float32), (0, 0), 3.0)
        img = 2000 + 500 * tex / tex.std() + 30 * rng.standard_normal((side, side))
        out.append(np.clip(np.rint(img), 0, 65535).astype(np.uint16))
    return out


def _run(side: int, n: int, *, hdf5: bool, rerun: bool, compression: str = "lzf") -> dict[str, float]:
    outputs = {"hdf5": hdf5, "rerun": rerun, "rerun_image_downsample": 4, "frames_compression": compression}
    scene = scene_from_dict({"source": {"kind": "synthetic"}, "outputs": outputs})
    rng = np.random.default_rng(0)
    frames = _frames(side, rng)
    step = 32
    x = np.arange(step / 2, side, step)
    ny = nx = len(x)
    field = VectorField(x=x, y=x, u=rng.standard_normal((ny, nx)).astype(np.float32),
                        v=rng.standard_normal((ny, nx)).astype(np.float32), valid=np.ones((ny, nx), bool),
                        quality=np.ones((ny, nx), np.float32))  # fmt: skip
    maps = {"strain_xx": np.zeros((ny, nx), np.float32), "mask": np.ones((ny, nx), bool)}
    with tempfile.TemporaryDirectory() as d:
        sinks = open_sinks(Path(d), scene, run_id="bench", versions={}, overwrite=False, has_truth=False)
        times = []
        for i in range(n):
            t0 = time.perf_counter()
            for s in sinks:
                s.write_frame(Frame(index=i, time_s=float(i), image=frames[i % 4]))
                if i:
                    metrics = {"hencky_areal": -0.001 * i, "valid_fraction": 1.0, "q_abs": 0.1}
                    s.write_result(PairResult(index=i, time_s=float(i), field=field, metrics=metrics, maps=maps))
            times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        for s in sinks:
            s.close({"reason": "completed"})
        close_s = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in Path(d).iterdir())
    t = np.array(times[1:]) * 1e3
    return {"p50_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)), "close_s": close_s,
            "mib_per_pair": size / 2**20 / n}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="Frames per case.")
    ap.add_argument("--json", type=Path, default=None, help="Also write the rows as JSON here.")
    args = ap.parse_args()
    rows = []
    print(f"{'frame':>6} {'sinks':>10} {'p50 ms':>8} {'p95 ms':>8} {'close s':>8} {'MiB/pair':>9}")
    for side in (512, 2048):
        cases = (
            ("hdf5 lzf", True, False, "lzf"),
            ("hdf5 gzip", True, False, "gzip"),
            ("hdf5 none", True, False, "none"),
            ("rerun", False, True, "lzf"),
            ("both lzf", True, True, "lzf"),
        )
        for name, h5, rrd, comp in cases:
            r = _run(side, args.frames, hdf5=h5, rerun=rrd, compression=comp)
            rows.append({"side_px": side, "sinks": name, **r})
            print(f"{side:>5}² {name:>10} {r['p50_ms']:8.2f} {r['p95_ms']:8.2f} {r['close_s']:8.2f} "
                  f"{r['mib_per_pair']:9.2f}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
