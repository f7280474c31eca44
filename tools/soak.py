"""Soak: many frames at the source's maximum speed through the whole pipeline; does anything leak or get lost?

The real `gelstream run` machinery (`gelstream.stream.pipeline.Pipeline`: source, PIV worker(s) and
aggregator as separate processes over ZeroMQ, run.h5 and run.rrd written) runs a synthetic free gel of
``--size``² uint16 frames with source pacing ``max``. While it runs, a thread samples the resident set
size (psutil ``memory_info().rss``) of every stage process, and of this supervising process, every
``--period-s``, together with how many frames the aggregator has analysed by then (from the pipeline's own
progress updates). At the end it reads run.h5 back and reports:

- frames lost: frames asked for minus frames in ``/frames/image`` (must be 0), and the sequence gaps;
- RSS per stage over time, and the verdict *flat*: after the warm-up (the first ``--warmup`` fraction of
  the frames), no stage's RSS rises more than ``--tolerance`` (10 %) above its level just after the
  warm-up (see `flatness`);
- throughput: pairs analysed per second between the first and last analysed pair, and in MiB/s of input.

    python -m gelstream.tools.soak --frames 10000 [--size 512] [--json PATH] [--png PATH]

Exit status 0 when no frame was lost, no gap was seen and every stage stayed flat; 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

TOLERANCE = 0.10
"""Largest (max - min) / min of a stage's RSS after warm-up that still counts as flat."""
WARMUP = 0.2
"""Fraction of the frames counted as warm-up (JIT compiles, caches and bounded histories filling)."""


def soak_scene(*, frames: int, size: int, preset: str = "fast", workers: int = 1, seed: int = 11,
               rerun: bool = True):
    """The soak's scene: a synthetic free gel, ``size``² px, source pacing ``max``, every output on.

    Returns
    -------
    Scene
    """
    from gelstream.stream.scene import scene_from_dict

    return scene_from_dict({
        "name": "soak",
        "description": f"Soak: {frames} synthetic {size}² frames at the source's maximum speed.",
        "interval_s": 1.0,
        "source": {"kind": "synthetic", "motion": "free", "n_frames": frames, "height_px": size,
                   "width_px": size, "seed": seed, "pacing": "max", "gel_width_px": int(size * 0.8),
                   "gel_height_px": int(size * 0.8)},
        "boundary": {"kind": "free"},
        "piv": {"preset": preset},
        "stream": {"n_workers": workers},
        "outputs": {"rerun": rerun},
    }, origin="soak")


class FrameClock:
    """Stands in for the pipeline's progress bar: remembers how far the aggregator is, and when."""

    def __init__(self) -> None:
        self.done = 0
        self.t_first: float | None = None
        self.t_last: float | None = None
        self.pairs_seen = 0

    def update(self, index: int, total: int | None) -> None:
        """The aggregator has analysed up to frame ``index``."""
        now = time.monotonic()
        if self.t_first is None:
            self.t_first = now
        self.t_last = now
        self.pairs_seen += 1
        self.done = max(self.done, index + 1)

    def phase(self, name: str) -> None:
        """The pipeline's phases (starting stages, waiting for the source, …): not shown here."""

    def tick(self) -> None:
        """Nothing to refresh."""

    def close(self) -> None:
        """Nothing to close."""


class RssSampler(threading.Thread):
    """Samples the RSS of every process of a `Pipeline` (and this one) every ``period_s``.

    ``samples`` holds ``(t_s, frames_done, {name: rss_bytes}, {name: cpu_s})`` with ``t_s`` from the sampler's
    start and ``cpu_s`` the process's user + system CPU time so far.
    """

    def __init__(self, pipeline: Any, clock: FrameClock, *, period_s: float) -> None:
        super().__init__(daemon=True, name="rss-sampler")
        self.pipeline = pipeline
        self.clock = clock
        self.period_s = period_s
        self.samples: list[tuple[float, int, dict[str, int], dict[str, float]]] = []
        self._stop_event = threading.Event()
        self._procs: dict[str, Any] = {}
        self.t0 = time.monotonic()

    def _rss(self) -> tuple[dict[str, int], dict[str, float]]:
        import psutil

        out: dict[str, int] = {}
        cpu: dict[str, float] = {}
        for name, popen in list(self.pipeline.procs.items()):
            if popen.poll() is not None:  # exited (a zombie until reaped reads 0)
                continue
            if name not in self._procs:
                try:
                    self._procs[name] = psutil.Process(popen.pid)
                except psutil.NoSuchProcess:
                    continue
            try:
                rss = self._procs[name].memory_info().rss
                times = self._procs[name].cpu_times()
            except (psutil.NoSuchProcess, psutil.AccessDenied):
                continue
            if rss > 0:
                out[name] = rss
                cpu[name] = times.user + times.system
        me = psutil.Process(os.getpid())
        out["supervisor"] = me.memory_info().rss
        cpu["supervisor"] = me.cpu_times().user + me.cpu_times().system
        return out, cpu

    def run(self) -> None:
        """Sample until `stop`."""
        self.t0 = t0 = time.monotonic()
        while not self._stop_event.is_set():
            self.samples.append((time.monotonic() - t0, self.clock.done, *self._rss()))
            self._stop_event.wait(self.period_s)

    def stop(self) -> None:
        """Stop sampling (joins the thread)."""
        self._stop_event.set()
        self.join(timeout=5)


def flatness(frames_done: np.ndarray, rss: np.ndarray, *, warmup_frames: int, last_frame: int,
             tolerance: float = TOLERANCE) -> dict[str, Any]:
    """Whether one process's RSS stays flat after the warm-up.

    The reference is the median RSS over the first tenth of the post-warm-up frames; the process is
    flat when its RSS never rises more than ``tolerance`` above it (a fall, e.g. a stage freeing its
    buffers as it finishes, is no leak).

    Parameters
    ----------
    frames_done : ndarray
        Frames analysed at each sample.
    rss : ndarray
        RSS at each sample, bytes (NaN where the process was not alive).
    warmup_frames : int
        Samples before this many analysed frames are warm-up.
    last_frame : int
        Samples after this many analysed frames (the shutdown) are left out.
    tolerance : float
        Largest relative rise above the reference that counts as flat.

    Returns
    -------
    dict
        ``n_samples``, ``rss_ref_mib`` (the reference), ``rss_end_mib``, ``rss_min_mib``, ``rss_max_mib``,
        ``growth`` ((max - ref) / ref), ``spread`` ((max - min) / min), ``slope_mib_per_1000_frames``
        (least-squares), ``flat`` (bool; None with fewer than 3 samples after warm-up).
    """
    frames_done = np.asarray(frames_done, dtype=np.float64)
    rss = np.asarray(rss, dtype=np.float64)
    keep = (frames_done >= warmup_frames) & (frames_done <= last_frame) & np.isfinite(rss) & (rss > 0)
    f, r = frames_done[keep], rss[keep] / 2**20
    if r.size < 3:
        return {"n_samples": int(r.size), "rss_ref_mib": None, "rss_end_mib": None, "rss_min_mib": None,
                "rss_max_mib": None, "growth": None, "spread": None, "slope_mib_per_1000_frames": None,
                "flat": None}
    early = f <= f[0] + 0.1 * (f[-1] - f[0])
    ref = float(np.median(r[early]))
    growth = float((r.max() - ref) / ref)
    slope = float(np.polyfit(f, r, 1)[0] * 1000) if np.ptp(f) > 0 else 0.0
    return {"n_samples": int(r.size), "rss_ref_mib": ref, "rss_end_mib": float(r[-1]),
            "rss_min_mib": float(r.min()), "rss_max_mib": float(r.max()), "growth": growth,
            "spread": float((r.max() - r.min()) / r.min()), "slope_mib_per_1000_frames": slope,
            "flat": bool(growth <= tolerance)}


def _cpu_share(samples: list, name: str, *, warmup_frames: int, last_frame: int) -> float | None:
    """CPU time of process ``name`` per wall second (1.0 = one core busy) between warm-up and the last frame."""
    pts = [(t, cpu[name]) for t, done, _, cpu in samples if name in cpu and warmup_frames <= done <= last_frame]
    if len(pts) < 2 or pts[-1][0] <= pts[0][0]:
        return None
    return (pts[-1][1] - pts[0][1]) / (pts[-1][0] - pts[0][0])


def _h5_counts(path: Path) -> dict[str, int]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError:  # the aggregator was killed before it closed the file: SWMR reads what was flushed
        f = h5py.File(path, "r", libver="latest", swmr=True)
    with f:
        return {"frames_in_h5": int(f["frames/image"].shape[0]) if "frames/image" in f else 0,
                "pairs_in_h5": int(f["frames/index"].shape[0])}


def soak(*, frames: int, size: int = 512, preset: str = "fast", workers: int = 1, period_s: float = 0.5,
         warmup: float = WARMUP, tolerance: float = TOLERANCE, out_dir: Path | None = None,
         max_wall_s: float | None = None, rerun: bool = True) -> dict[str, Any]:
    """Run the soak; returns the report (see the module docstring).

    Parameters
    ----------
    frames, size : int
        Frames to send and their side, px.
    preset : str
        PIV preset of the scene.
    workers : int
        PIV worker processes.
    period_s : float
        RSS sampling period, s.
    warmup : float
        Fraction of the frames counted as warm-up.
    tolerance : float
        Largest relative RSS spread after warm-up that counts as flat.
    out_dir : Path, optional
        Where run.h5/run.rrd go (kept); default a temporary folder, removed at the end.
    max_wall_s : float, optional
        Stop the run in order (as Ctrl-C does) after this long and report what was done by then.
    rerun : bool
        Write run.rrd (off only to tell which sink holds memory).
    """
    from gelstream.errors import bad_value
    from gelstream.stream.pipeline import Pipeline

    if frames < 10:
        raise bad_value("--frames", frames, "give at least 10 frames")
    if not 0 <= warmup < 1:
        raise bad_value("--warmup", warmup, "give a fraction in [0, 1)")
    scene = soak_scene(frames=frames, size=size, preset=preset, workers=workers, rerun=rerun)
    tmp = out_dir is None
    out = Path(tempfile.mkdtemp(prefix="gs-soak-")) if tmp else Path(out_dir)
    clock = FrameClock()
    pipe = Pipeline(scene, out, overwrite=True, progress=False, label="soak")
    pipe.progress = clock
    sampler = RssSampler(pipe, clock, period_s=period_s)
    load_before = os.getloadavg()
    t0 = time.monotonic()
    sampler.start()
    timer = threading.Timer(max_wall_s, pipe.request_stop, args=("interrupted",)) if max_wall_s else None
    if timer is not None:
        timer.daemon = True
        timer.start()
    try:
        summary = pipe.run(handle_signals=True)
    finally:
        sampler.stop()
        if timer is not None:
            timer.cancel()
    wall_s = time.monotonic() - t0
    try:
        h5 = _h5_counts(out / "run.h5")
        sizes = {name: (out / name).stat().st_size for name in ("run.h5", "run.rrd") if (out / name).exists()}
    finally:
        if tmp:
            shutil.rmtree(out, ignore_errors=True)
    stop = summary.get("run_stop", {})
    counts = stop.get("counts", {})
    names = sorted({n for _, _, d, _ in sampler.samples for n in d}, key=lambda n: (n == "supervisor", n))
    t = np.array([s[0] for s in sampler.samples])
    done = np.array([s[1] for s in sampler.samples])
    series = {n: np.array([s[2].get(n, np.nan) for s in sampler.samples], dtype=np.float64) for n in names}
    warmup_frames = round(warmup * frames)
    last_frame = int(done.max()) if done.size else 0
    # the run proper ends with the last analysed pair; closing the files afterwards is reported apart
    t_end = (clock.t_last - sampler.t0) if clock.t_last is not None else np.inf
    running = t <= t_end + 1e-9
    verdict = {n: flatness(done, np.where(running, series[n], np.nan), warmup_frames=warmup_frames,
                           last_frame=last_frame, tolerance=tolerance) for n in names}
    for n in names:
        closing = series[n][~running]
        closing = closing[np.isfinite(closing)]
        verdict[n]["rss_closing_peak_mib"] = float(closing.max() / 2**20) if closing.size else None
    for n in names:
        verdict[n]["cpu_cores"] = _cpu_share(sampler.samples, n, warmup_frames=warmup_frames, last_frame=last_frame)
    pairs = h5["pairs_in_h5"]
    span = (clock.t_last - clock.t_first) if clock.t_first is not None and clock.t_last else float("nan")
    pairs_per_s = (clock.pairs_seen - 1) / span if span and span > 0 else float("nan")
    sent = counts.get("frames_sent")  # None: the aggregator was killed before its summary
    frames_lost = sent - h5["frames_in_h5"] if sent is not None else None  # sent but not in run.h5
    ok = (stop.get("reason") == "completed" and sent == frames and frames_lost == 0 and not stop.get("gaps")
          and pairs == frames - 1 and all(v["flat"] for v in verdict.values()))
    return {
        "frames_requested": frames, "size_px": size, "preset": preset, "workers": workers, "rerun": rerun,
        "reason": stop.get("reason"), "frames_sent": counts.get("frames_sent"),
        "frames_recorded": counts.get("frames_recorded"), **h5,
        "frames_not_sent": frames - sent if sent is not None else None,
        "max_wall_s": max_wall_s,
        "aggregator_pending_peak": counts.get("pending_peak"), "frames_lost": frames_lost,
        "rerun_queue": {k: counts.get(k) for k in ("rerun_queue_peak", "rerun_frames_dropped",
                                                   "rerun_pair_images_dropped", "rerun_sink_errors")},
        "pairs_lost": max(0, sent - 1 - pairs) if sent is not None else None, "gaps": stop.get("gaps", []),
        "bad_counts": {k: v for k, v in counts.items() if k.startswith("bad_") and v},
        "wall_s": wall_s, "analysis_span_s": span, "pairs_per_s": pairs_per_s,
        "input_mib_per_s": pairs_per_s * size * size * 2 / 2**20,
        "timings_median_s": summary.get("timings", {}), "output_bytes": sizes,
        "warmup_frames": warmup_frames, "tolerance": tolerance, "period_s": period_s,
        "rss_verdict": verdict, "flat": all(v["flat"] for v in verdict.values()), "ok": bool(ok),
        "rss_series": {"t_s": t.tolist(), "frames_done": done.tolist(),
                       "rss_mib": {n: [None if not np.isfinite(v) else round(v / 2**20, 2) for v in series[n]]
                                   for n in names}},
        "machine": {"cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "loadavg_before": load_before, "loadavg_after": os.getloadavg()},
    }


def table(report: dict[str, Any]) -> str:
    """The report as text: counts, throughput, and one line per stage."""
    r = report
    lines = [
        f"soak: {r['frames_requested']} frames of {r['size_px']}² u16, preset {r['preset']}, "
        f"{r['workers']} worker(s); run {r['reason']}",
        f"  frames sent {r['frames_sent']}, recorded {r['frames_recorded']}, in run.h5 {r['frames_in_h5']}; "
        f"frames lost {r['frames_lost']}, pairs lost {r['pairs_lost']}, gaps {r['gaps']}"
        + (f"; stopped at the time limit, {r['frames_not_sent']} frames not sent" if r["frames_not_sent"] else ""),
        f"  throughput {r['pairs_per_s']:.1f} pairs/s ({r['input_mib_per_s']:.1f} MiB/s of frames), "
        f"wall {r['wall_s']:.1f} s (analysis {r['analysis_span_s']:.1f} s); "
        f"aggregator held at most {r['aggregator_pending_peak']} messages",
        "  rerun queue: " + ", ".join(f"{k.removeprefix('rerun_')} {v}" for k, v in r.get("rerun_queue", {}).items()),
        f"  RSS after warm-up ({r['warmup_frames']} frames) until the last pair; flat: never more than "
        f"{r['tolerance']:.0%} above the level just after warm-up (ref); closing = peak while the files close:",
        f"  {'stage':<12} {'samples':>7} {'ref MiB':>8} {'end MiB':>8} {'min':>7} {'max':>7} {'growth':>7} "
        f"{'MiB/1000 fr':>11} {'CPU cores':>9} {'closing':>8}  verdict",
    ]
    for name, v in r["rss_verdict"].items():
        if v["flat"] is None:
            lines.append(f"  {name:<12} {v['n_samples']:>7}  too few samples after warm-up")
            continue
        lines.append(f"  {name:<12} {v['n_samples']:>7} {v['rss_ref_mib']:>8.1f} {v['rss_end_mib']:>8.1f} "
                     f"{v['rss_min_mib']:>7.1f} {v['rss_max_mib']:>7.1f} {v['growth']:>+7.1%} "
                     f"{v['slope_mib_per_1000_frames']:>+11.2f} {_fmt_cpu(v.get('cpu_cores')):>9} "
                     f"{_fmt_mib(v.get('rss_closing_peak_mib')):>8}  "
                     f"{'flat' if v['flat'] else 'NOT FLAT'}")
    lines.append(f"  verdict: {'PASS' if r['ok'] else 'FAIL'} (every frame sent and in run.h5, no gap, every stage "
                 "flat)")
    return "\n".join(lines)


def _fmt_cpu(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _fmt_mib(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def plot(report: dict[str, Any], path: Path) -> list[Path]:
    """RSS of every stage against frames analysed, the warm-up shaded (tools/figstyle.py)."""
    from gelstream.tools import figstyle as fs

    fig, ax = fs.figure(height_in=3.6)
    s = report["rss_series"]
    done = np.asarray(s["frames_done"], dtype=np.float64)
    for i, (name, values) in enumerate(s["rss_mib"].items()):
        y = np.array([np.nan if v is None else v for v in values], dtype=np.float64)
        ax.plot(done, y, **fs.series_style(run=i), label=name)
    ax.axvspan(0, report["warmup_frames"], color="0.9", zorder=0, label="warm-up")
    ax.set_xlabel("frames analysed")
    ax.set_ylabel("resident memory (MiB)")
    ax.set_ylim(bottom=0)
    ax.set_title(f"soak: {report['frames_requested']} frames of {report['size_px']}² at max speed, "
                 f"{report['pairs_per_s']:.1f} pairs/s", fontsize="medium")
    fs.legend(ax, outside=True)
    return fs.save(fig, path)


def main(argv: list[str] | None = None) -> int:
    """Run the soak, print the table, write JSON/PNG on request."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, required=True, help="frames to send (the full soak: 10000)")
    parser.add_argument("--size", type=int, default=512, help="frame side, px (default 512)")
    parser.add_argument("--preset", default="fast", choices=["fast", "balanced", "accurate"], help="PIV preset")
    parser.add_argument("--workers", type=int, default=1, help="PIV worker processes (default 1)")
    parser.add_argument("--period-s", type=float, default=0.5, help="RSS sampling period, s")
    parser.add_argument("--warmup", type=float, default=WARMUP, help="fraction of frames that is warm-up")
    parser.add_argument("--tolerance", type=float, default=TOLERANCE, help="flat: (max-min)/min at most this")
    parser.add_argument("--json", type=Path, default=None, help="write the report (with the RSS series) here")
    parser.add_argument("--png", type=Path, default=None, help="draw RSS over frames into this PNG")
    parser.add_argument("--max-wall-s", type=float, default=None,
                        help="stop the run in order after this many seconds and report what was done")
    parser.add_argument("--no-rerun", action="store_true", help="no run.rrd (to tell which sink holds memory)")
    parser.add_argument("--out", type=Path, default=None,
                        help="keep run.h5/run.rrd in this folder (default: a temporary one, removed)")
    args = parser.parse_args(argv)
    report = soak(frames=args.frames, size=args.size, preset=args.preset, workers=args.workers,
                  period_s=args.period_s, warmup=args.warmup, tolerance=args.tolerance, out_dir=args.out,
                  max_wall_s=args.max_wall_s, rerun=not args.no_rerun)
    print(table(report), flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=1))
        print(f"wrote {args.json}")
    if args.png is not None:
        for p in plot(report, args.png):
            print(f"wrote {p}")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
