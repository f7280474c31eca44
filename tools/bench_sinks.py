"""Cost of the sinks per frame pair: run.h5 (raw frame gzip or lzf + PIV + metrics, flushed) and run.rrd.

Usage::

    flock /tmp/gelstream-bench.lock .venv/bin/python -m gelstream.tools.bench_sinks [--frames N] \
        [--json OUT.json] [--plot OUT.png]

Prints a table: per-pair time (median, p95), close time, MiB written per pair
and the frames' compression ratio, for 512² and 2048² uint16 camera-like
frames, each sink alone and both, gzip (level 1 + shuffle, the default: every
HDF5 tool reads it) side by side with lzf (faster, needs h5py's filter) and no
compression, measured in one run. ``--plot`` draws time and size per pair in
the shared figure style. The rerun sink runs behind its queue (`BackgroundSink`), as in a run: its
per-pair time is what the aggregator pays, its close includes the drain.

``--slowed``: a rerun sink slowed on purpose (``delay_s`` per image set), fed at the analysis' pace,
inline against behind its queue: the aggregator's time per pair, drops, metrics kept.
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


def _run(side: int, n: int, *, hdf5: bool, rerun: bool, compression: str = "gzip") -> dict[str, float]:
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


def slowed(n: int = 60, *, delay_s: float = 0.05, pace_s: float = 0.02, side: int = 512) -> list[dict]:
    """A rerun sink slowed by ``delay_s`` per image set, fed a pair every ``pace_s``: inline vs behind the queue.

    Returns one row per mode: the time the caller (the aggregator) spent per pair (p50, p95), the whole
    feed's wall time against the analysis' own pace (``n * pace_s``), the drain at the end, and the images
    dropped (`BackgroundSink`); the metrics of every pair are in the recording in both modes.
    """
    from gelstream.stream.sinks.background import BackgroundSink
    from gelstream.stream.sinks.rerun_sink import RerunSink, read_rrd

    scene = scene_from_dict({"source": {"kind": "synthetic"}, "outputs": {"hdf5": False, "rerun_image_downsample": 4}})
    rng = np.random.default_rng(0)
    frames = _frames(side, rng)
    x = np.arange(16.0, side, 32.0)
    k = len(x)
    field = VectorField(x=x, y=x, u=rng.standard_normal((k, k)).astype(np.float32),
                        v=rng.standard_normal((k, k)).astype(np.float32), valid=np.ones((k, k), bool),
                        quality=np.ones((k, k), np.float32))  # fmt: skip
    rows = []
    for mode in ("inline", "background"):
        with tempfile.TemporaryDirectory() as d:
            inner = RerunSink(Path(d) / "run.rrd", scene, run_id=mode, overwrite=False, delay_s=delay_s)
            sink = BackgroundSink(inner, max_images=8) if mode == "background" else inner
            times = []
            t_start = time.perf_counter()
            for i in range(n):
                t0 = time.perf_counter()
                sink.write_frame(Frame(index=i, time_s=float(i), image=frames[i % 4]))
                if i:
                    sink.write_result(PairResult(index=i, time_s=float(i), field=field,
                                                 metrics={"hencky_areal": -0.001 * i}))  # fmt: skip
                times.append(time.perf_counter() - t0)
                time.sleep(max(0.0, pace_s - (time.perf_counter() - t0)))
            fed_s = time.perf_counter() - t_start
            t0 = time.perf_counter()
            counts = sink.run_stop_counts() if mode == "background" else {}
            sink.close({"reason": "completed"})
            drain_s = time.perf_counter() - t0
            got = read_rrd(Path(d) / "run.rrd")
        t = np.array(times[1:]) * 1e3
        rows.append({"mode": mode, "pairs": n - 1, "delay_s": delay_s, "pace_s": pace_s,
                     "p50_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)), "fed_s": fed_s,
                     "pace_total_s": n * pace_s, "close_s": drain_s,
                     "frames_dropped": counts.get("rerun_frames_dropped", 0),
                     "pair_images_dropped": counts.get("rerun_pair_images_dropped", 0),
                     "metrics_in_rrd": len(got["scalars"].get("/metrics/hencky_areal", {}))})  # fmt: skip
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="Frames per case.")
    ap.add_argument("--json", type=Path, default=None, help="Also write the rows as JSON here.")
    ap.add_argument("--plot", type=Path, default=None, help="Also draw the table (PNG, shared figure style).")
    ap.add_argument("--slowed", action="store_true",
                    help="only the slowed rerun sink: inline against behind its queue (BackgroundSink)")
    args = ap.parse_args()
    if args.slowed:
        rows = slowed(args.frames)
        print(f"rerun sink slowed by {rows[0]['delay_s'] * 1e3:.0f} ms per image set, a pair every "
              f"{rows[0]['pace_s'] * 1e3:.0f} ms ({rows[0]['pairs']} pairs of 512² frames)")  # fmt: skip
        print(f"{'mode':>11} {'p50 ms':>8} {'p95 ms':>8} {'fed s':>7} {'pace s':>7} {'close s':>8} "
              f"{'frames dropped':>15} {'pair images dropped':>20} {'metrics in rrd':>15}")  # fmt: skip
        for r in rows:
            print(f"{r['mode']:>11} {r['p50_ms']:8.2f} {r['p95_ms']:8.2f} {r['fed_s']:7.2f} {r['pace_total_s']:7.2f} "
                  f"{r['close_s']:8.2f} {r['frames_dropped']:>15} {r['pair_images_dropped']:>20} "
                  f"{r['metrics_in_rrd']:>15}")  # fmt: skip
        if args.json:
            args.json.write_text(json.dumps(rows, indent=2))
        return
    rows = []
    print(f"{'frame':>6} {'sinks':>10} {'p50 ms':>8} {'p95 ms':>8} {'close s':>8} {'MiB/pair':>9} {'ratio':>6}")
    for side in (512, 2048):
        cases = (
            ("hdf5 gzip", True, False, "gzip"),
            ("hdf5 lzf", True, False, "lzf"),
            ("hdf5 none", True, False, "none"),
            ("rerun", False, True, "gzip"),
            ("both gzip", True, True, "gzip"),
        )
        raw = None
        for name, h5, rrd, comp in cases:
            r = _run(side, args.frames, hdf5=h5, rerun=rrd, compression=comp)
            if name == "hdf5 none":
                raw = r["mib_per_pair"]
            rows.append({"side_px": side, "sinks": name, **r})
        for r in rows[-len(cases):]:
            r["ratio_vs_none"] = raw / r["mib_per_pair"] if raw and r["sinks"].startswith("hdf5") else None
            ratio = f"{r['ratio_vs_none']:6.2f}" if r["ratio_vs_none"] else f"{'':6}"
            print(f"{side:>5}² {r['sinks']:>10} {r['p50_ms']:8.2f} {r['p95_ms']:8.2f} {r['close_s']:8.2f} "
                  f"{r['mib_per_pair']:9.2f} {ratio}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    if args.plot:
        plot(rows, args.plot)


def plot(rows: list[dict], path: Path, formats: tuple[str, ...] | None = None) -> list[Path]:
    """Time and size per pair of each case, per frame size (shared figure style)."""
    from gelstream.tools import figstyle as fs

    fig, (ax_t, ax_s) = fs.figure(2, 1, width_in=10, height_in=3.8)
    names = list(dict.fromkeys(r["sinks"] for r in rows))
    sides = sorted({r["side_px"] for r in rows})
    width = 0.8 / len(sides)
    for k, side in enumerate(sides):
        sel = {r["sinks"]: r for r in rows if r["side_px"] == side}
        x = np.arange(len(names)) + (k - (len(sides) - 1) / 2) * width
        style = {"color": fs.run_color(k), "width": width, "label": f"{side} × {side} px uint16 frames"}
        ax_t.bar(x, [sel[n]["p50_ms"] for n in names], **style)
        ax_t.errorbar(x, [sel[n]["p50_ms"] for n in names],
                      yerr=[[0] * len(names), [sel[n]["p95_ms"] - sel[n]["p50_ms"] for n in names]],
                      fmt="none", ecolor="0.3", capsize=2, lw=0.8)  # fmt: skip
        ax_s.bar(x, [sel[n]["mib_per_pair"] for n in names], **style)
    for ax in (ax_t, ax_s):
        ax.set_xticks(np.arange(len(names)), [fs.wrap(n, 10) for n in names])
        ax.set_yscale("log")
        ax.set_xlabel("sinks (HDF5 frame compression)")
    ax_t.set_ylabel("time per frame pair (ms; bar: median, whisker: p95)")
    ax_s.set_ylabel("written per frame pair (MiB)")
    fs.legend(ax_s, outside=False, loc="upper left")
    return fs.save(fig, path, formats=formats)


if __name__ == "__main__":
    main()
