"""Benchmark: time per frame of the whole metrics chain (`OnlineAnalysis.update`) and its stages.

Default case: a 2048 x 2048 frame, a 128 x 128 PIV grid (16k vectors), a full
500-frame correlation history, a pinned scene with every metric and event on.
Prints a table (median and 90th percentile, ms per frame) and optionally writes JSON.

Run under the shared lock (2 cores for everyone):

    flock /tmp/gelstream-bench.lock .venv/bin/python tools/bench_metrics.py [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np


def _fields(n_grid: int, spacing: float, n: int, rng: np.random.Generator):
    from gelstream.analysis.vectorfield import VectorField

    x = (np.arange(n_grid) * spacing + spacing / 2).astype(np.float32)
    c = float(x.mean())
    gx, gy = np.meshgrid(x - c, x - c)
    out = []
    for _ in range(n):
        s = -0.003
        u = (s * gx + rng.normal(0, 0.05, gx.shape)).astype(np.float32)
        v = (s * gy + rng.normal(0, 0.05, gx.shape)).astype(np.float32)
        out.append(VectorField(x=x, y=x, u=u, v=v, valid=np.ones(u.shape, bool), quality=np.ones(u.shape, np.float32)))
    return out


def _image(size: int, walls: tuple[float, float], rng: np.random.Generator) -> np.ndarray:
    y, x = np.mgrid[0:size, 0:size]
    gel = (y > size * 0.28) & (y < size * 0.72) & (x >= walls[0]) & (x <= walls[1])
    img = 400 + gel * 1600 + rng.normal(0, 60, (size, size))
    return np.clip(img, 0, 65535).astype(np.uint16)


def _time(fn, n: int) -> list[tuple[float, float]]:
    """Wall and process-CPU seconds of each of ``n`` calls (CPU time is less sensitive to other load)."""
    out = []
    for _ in range(n):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        out.append((time.perf_counter() - t0, time.process_time() - c0))
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; return 0."""
    from gelstream.analysis.accumulate import LagrangianAccumulator
    from gelstream.analysis.intermittency import CorrelationHistory
    from gelstream.analysis.online import OnlineAnalysis
    from gelstream.analysis.order import nematic_order
    from gelstream.analysis.pathways import PathwayDetector
    from gelstream.analysis.segmentation import segment_gel
    from gelstream.analysis.strain import strain_field
    from gelstream.analysis.stress import activity, stress

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--image-px", type=int, default=2048, help="frame side, px")
    p.add_argument("--grid", type=int, default=128, help="PIV grid side (nodes)")
    p.add_argument("--history", type=int, default=500, help="correlation history, frames")
    p.add_argument("--frames", type=int, default=30, help="timed frames per stage")
    p.add_argument("--k", type=int, default=3, help="plane-fit neighbourhood")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
    a = p.parse_args(argv)

    rng = np.random.default_rng(0)
    spacing = a.image_px / a.grid
    walls = (0.1 * a.image_px, 0.9 * a.image_px)
    n_pool = 8
    fields = _fields(a.grid, spacing, n_pool, rng)
    images = [_image(a.image_px, walls, rng) for _ in range(2)]
    st = strain_field(fields[0], k=a.k)

    stages: dict[str, list[tuple[float, float]]] = {}
    i = iter(range(10**9))
    stages["strain (plane fit, E, J)"] = _time(lambda: strain_field(fields[next(i) % n_pool], k=a.k), a.frames)
    lag_f = LagrangianAccumulator()
    stages["lagrangian accumulation, composing F"] = _time(lambda: lag_f.add(fields[next(i) % n_pool], st), a.frames)
    lag = LagrangianAccumulator(compose_f=False)
    stages["lagrangian accumulation, 0.5 ln J only (online)"] = _time(lambda: lag.add(fields[next(i) % n_pool], st),
                                                                      a.frames)
    stages["order (|Q|, cos2theta)"] = _time(lambda: nematic_order(st.exx, st.eyy, st.exy), a.frames)
    hist = CorrelationHistory(history_frames=a.history)
    for k in range(a.history):
        hist.add(fields[k % n_pool].u)
    stages[f"intermittency (history {a.history})"] = _time(lambda: hist.add(fields[next(i) % n_pool].u), a.frames)
    stages["stress + activity"] = _time(lambda: activity(stress(lag.cum_field, lag.last_step, 10.0)), a.frames)
    stages[f"segmentation ({a.image_px}^2)"] = _time(lambda: segment_gel(images[next(i) % 2], walls_px=walls),
                                                     a.frames)
    seg = segment_gel(images[0], walls_px=walls)
    det = PathwayDetector(enabled=("detachment", "hourglass", "local_rupture", "global_rupture"), walls_px=walls)
    stages["pathways"] = _time(lambda: det.update(seg, index=0, time_s=0.0), a.frames)

    oa = OnlineAnalysis(interval_s=10.0, boundary="pinned", walls_px=walls, history_frames=a.history,
                        events=("stall_end", "detachment", "hourglass", "local_rupture", "global_rupture"))
    for k in range(a.history):  # fill the history (untimed)
        oa.update(fields[k % n_pool], images[k % 2] if k >= a.history - 3 else None, index=k, time_s=10.0 * k)
    stages["WHOLE CHAIN OnlineAnalysis.update"] = _time(
        lambda: oa.update(fields[next(i) % n_pool], images[next(i) % 2], index=a.history + next(i), time_s=0.0),
        a.frames)
    oa2 = OnlineAnalysis(interval_s=10.0, boundary="free", history_frames=a.history, boundary_strain=False)
    for k in range(a.history):
        oa2.update(fields[k % n_pool], None, index=k, time_s=10.0 * k)
    stages["whole chain, no segmentation (free, boundary off)"] = _time(
        lambda: oa2.update(fields[next(i) % n_pool], None, index=a.history + next(i), time_s=0.0), a.frames)

    rows = []
    print(f"bench_metrics: frame {a.image_px}^2, grid {a.grid}x{a.grid} ({a.grid**2} vectors), k={a.k}, "
          f"history {a.history}, {a.frames} timed frames; {platform.processor() or platform.machine()}, "
          f"python {sys.version.split()[0]}")
    print(f"{'stage':<52} {'median ms':>10} {'p90 ms':>8} {'cpu ms':>8}")
    for name, ts in stages.items():
        ms = np.array(ts) * 1e3
        rows.append({"stage": name, "median_ms": float(np.median(ms[:, 0])),
                     "p90_ms": float(np.percentile(ms[:, 0], 90)), "cpu_median_ms": float(np.median(ms[:, 1]))})
        print(f"{name:<52} {rows[-1]['median_ms']:>10.1f} {rows[-1]['p90_ms']:>8.1f} {rows[-1]['cpu_median_ms']:>8.1f}")
    try:
        load = f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    except OSError:
        load = "load unknown"
    print(f"({load}; wall times inflate under other load, CPU time less so)")
    whole = rows[-2]["median_ms"]
    print(f"target <= 50 ms per frame for the whole chain: {'MET' if whole <= 50 else 'NOT MET'} ({whole:.1f} ms)")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"params": vars(a), "rows": rows, "target_ms": 50.0, "load": load}, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
