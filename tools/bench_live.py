"""Live benchmark: the whole pipeline, through its real processes, against the PIV engine alone and OpenPIV.

For each frame size, preset and number of workers it replays a generated TIFF
(``gelstream replay STACK.tif --out DIR --workers N``: source, workers and
aggregator as separate processes, real ZeroMQ sockets, run.h5 and run.rrd
written) of a real photograph (scikit-image's grass, gravel or brick, the
``photo`` texture of `gelstream.acquisition.synthetic`) under a known uniform
contraction, and measures:

- **sustained time per frame** at max pacing, by the two-length difference
  ``(wall(long) - wall(short)) / (extra frames)``, so start-up and shutdown are subtracted;
- **start-up**: from the command to the first pair analysed (the first ``update`` on the
  aggregator's PUB socket), against a fresh interpreter importing the stack
  (``python -c 'import gelstream.stream, gelstream.analysis, rerun, h5py, zmq'``) in the same run;
- **latency** frame read -> metrics written (p50, p95) at max pacing and at a real
  interval (``--speed 1``, an interval of ``REAL_INTERVAL_X`` times the engine's per-pair time, at least
  ``REAL_INTERVAL_SUSTAINED_X`` times the sustained time at max pacing), over the frames read once the
  start-up backlog is worked off (``latency_steady_s``); against the run's own per-pair PIV time (median);
- **CPU time per stage** (user + system, from /proc, per frame) and **peak resident memory**
  (VmHWM) of every worker;
- the **engine alone**: exactly what a worker runs (`engine_alone`: the run's scene as the worker gets it in
  ``run_start``, the worker's `PairAnalyser` over the same uint16 frames in blocks with the predictor chain,
  warm, on the threads a single worker gets; also on the threads each of 2 workers gets), and **OpenPIV
  windef 64 -> 32** on pairs of the same stack.

Ratios are what count (one machine, one run). Heavy: run it under the shared lock, in
chunks of a few minutes::

    flock /work/notes/heavy.lock .venv/bin/python -m gelstream.tools.bench_live --quick
    flock /work/notes/heavy.lock .venv/bin/python -m gelstream.tools.bench_live --sizes 512 --json live-512.json
    .venv/bin/python -m gelstream.tools.bench_live --table live-512.json live-2048.json   # the README table
    flock /work/notes/heavy.lock .venv/bin/python -m gelstream.tools.bench_live --startup-ab 4 --sizes 512

``--startup-ab ROUNDS`` measures only the start-up, with the stages forked from the supervisor (the
default, `gelstream.stream.stage_fork`) and spawned as fresh interpreters (``GELSTREAM_STAGE_START=spawn``),
alternated in one run.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

SIZES = (512, 1024, 2048)
PRESETS = ("fast", "balanced", "accurate")
WORKERS = (1, 2)
LENGTHS = {512: (20, 60), 1024: (10, 30), 2048: (6, 18)}
QUICK_LENGTHS = {512: (10, 30), 1024: (6, 14), 2048: (4, 8)}
RATE = 0.004
"""Contraction per frame (isotropic, about the frame centre): the areal Hencky strain per step is ln(1 - RATE)."""
REAL_INTERVAL_X = 3.0
"""The real-pacing interval, in units of the engine's own per-pair time ...

At 2x (sessions 3-4) the interval was only ~1.5x the pipeline's capacity at 512²: the start-up backlog (the frames
read while the stages start, ~25) was not worked off within the run, and the latency read that queue."""
REAL_INTERVAL_SUSTAINED_X = 2.0
"""... and at least this many times the sustained time per frame at max pacing, so the run keeps up with headroom
and works off the start-up backlog early: the latency is that of the frames read once it has
(``latency_steady_s``; their number is ``latency_steady_n``). At 1.5x (512², load 6) the ~35 frames read during
the start-up took most of the 60-frame run to work off (8-13 steady frames); at 2x about half the run is steady."""
IMPORT_STACK = "import gelstream.stream, gelstream.analysis, rerun, h5py, zmq"
SAMPLE_S = 0.1


# ----------------------------------------------------------------------------- the recording


def contraction_stack(size: int, n_frames: int, *, rate: float = RATE, seed: int = 0) -> np.ndarray:
    """``(n_frames, size, size)`` uint16 frames of a photograph contracting uniformly about the centre.

    Frame ``i`` shows the material at ``c + (x - c) / s_i`` of frame 0 with ``s_i = (1 - rate)^i``
    (exact: every frame is sampled from one texture, never from another frame), plus 1 % camera noise.
    """
    import cv2

    from gelstream.acquisition.synthetic import make_texture

    big = int(np.ceil(size / (1 - rate) ** n_frames)) + 8
    big += (big - size) % 2
    tex = make_texture((big, big), seed=seed, oversample=1, kind="photo")
    c_big, c = (big - 1) / 2.0, (size - 1) / 2.0
    rng = np.random.default_rng(seed)
    out = np.empty((n_frames, size, size), np.uint16)
    for i in range(n_frames):
        s = (1 - rate) ** i
        # output pixel x samples texture at c_big + (x - c) / s
        m = np.array([[1 / s, 0, c_big - c / s], [0, 1 / s, c_big - c / s]], np.float64)
        img = cv2.warpAffine(tex, m, (size, size), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REFLECT)  # inverse map: dst(x) = src(M x)
        img = 1000 + 20000 * img + rng.normal(0, 200, img.shape)
        out[i] = np.clip(img, 0, 65535).astype(np.uint16)
    return out


def write_stack(path: Path, stack: np.ndarray) -> None:
    """An ImageJ TIFF (TYX) without a frame interval (the scene gives it, so one file serves every pacing)."""
    import tifffile

    tifffile.imwrite(path, stack, imagej=True, metadata={"axes": "TYX"})


def write_scene(path: Path, preset: str, interval_s: float, stack: Path) -> None:
    """A replay scene: free boundary, the whole frame, ``preset`` (the replay puts its own TIFF as the source)."""
    path.write_text(
        f'schema_version = 1\nname = "bench-live"\ndescription = "bench_live: uniform contraction of a photograph"\n'
        f'interval_s = {interval_s}\n\n[source]\nkind = "tiff"\npath = "{stack}"\n\n[piv]\npreset = "{preset}"\n'
    )


# ----------------------------------------------------------------------------- one run through the CLI


class _Watcher(threading.Thread):
    """Samples the stages' CPU time and peak RSS from /proc and notes the first ``update`` on the PUB socket."""

    def __init__(self, out: Path, t0: float) -> None:
        super().__init__(daemon=True)
        self.out, self.t0 = out, t0
        self.stop = threading.Event()
        self.pids: dict[str, int] = {}
        self.cpu: dict[str, float] = {}
        self.hwm: dict[str, int] = {}
        self.first_update_s: float | None = None
        self.updates = 0
        self.update_times: list[float] = []  # s since t0 of every ``update`` seen

    def _read_pids(self) -> None:
        log = self.out / "run.log"
        if log.exists():
            for name, pid in re.findall(r"\[pipeline\] started (\S+) pid (\d+)", log.read_text(errors="replace")):
                self.pids.setdefault(name, int(pid))

    def _sample(self) -> None:
        tick = os.sysconf("SC_CLK_TCK")
        for name, pid in self.pids.items():
            try:
                stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                self.cpu[name] = (int(stat[11]) + int(stat[12])) / tick  # utime, stime
                for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                    if line.startswith("VmHWM:"):
                        self.hwm[name] = max(self.hwm.get(name, 0), int(line.split()[1]) * 1024)
            except (OSError, IndexError, ValueError):
                pass  # not started yet or gone: keep the last sample

    def run(self) -> None:
        import zmq

        ctx = zmq.Context()
        sub = None
        sampled = -SAMPLE_S
        try:
            while not self.stop.is_set():
                if time.perf_counter() - sampled >= SAMPLE_S:  # /proc and run.log: every SAMPLE_S
                    self._read_pids()
                    self._sample()
                    sampled = time.perf_counter()
                if sub is None and (self.out / "endpoints.json").exists():
                    try:
                        ep = json.loads((self.out / "endpoints.json").read_text())["events"]
                    except (ValueError, KeyError):
                        ep = None
                    if ep:
                        sub = ctx.socket(zmq.SUB)
                        sub.setsockopt(zmq.LINGER, 0)
                        sub.setsockopt(zmq.SUBSCRIBE, b"update")
                        sub.connect(ep)
                if sub is None:
                    time.sleep(0.02)
                    continue
                if sub.poll(20):  # updates are time-stamped to ~the poll period
                    while sub.poll(0):
                        sub.recv_multipart()
                        now = time.perf_counter() - self.t0
                        self.updates += 1
                        self.update_times.append(now)
                        if self.first_update_s is None:
                            self.first_update_s = now
        finally:
            if sub is not None:
                sub.close(0)
            ctx.term()


def _cli_timings(stdout: str, which: str = "median") -> dict[str, float]:
    """The ``timings (median): piv 81.0 ms, ...`` (or ``(p95)``) line the CLI prints, in s."""
    m = re.search(rf"timings \({which}\): (.*)", stdout)
    out: dict[str, float] = {}
    if m:
        for item in m.group(1).split(","):
            parts = item.split()
            if len(parts) == 3 and parts[2] == "ms":
                out[parts[0]] = float(parts[1]) / 1e3
    return out


def _run_stop(h5: Path) -> dict[str, Any]:
    import h5py

    try:
        with h5py.File(h5, "r") as f:
            doc = json.loads(f.attrs["run_stop"])
            hencky = f["metrics/hencky_areal"][()] if "metrics/hencky_areal" in f else np.array([])
    except (OSError, KeyError, ValueError):
        return {}
    doc["_hencky"] = [float(x) for x in np.ravel(hencky)]
    return doc


LOG_LINE = re.compile(r"^\[(\S+)\] (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) \S+ \S+ (.*)$")
PHASES = {  # start-up phase -> (stage prefix, text of its log line; None: the stage's first line)
    "source_up": ("source", None), "aggregator_up": ("aggregator", None), "worker_up": ("worker-0", None),
    "sinks_open": ("aggregator", "frames of"), "first_worker_ready": ("source", "first worker"),
    "worker_warm": ("worker-0", "warm"),
}
"""Where the start-up goes: seconds from the command to each stage's first log line (its imports done), to the
aggregator's sinks open, to the first worker's credit at the source, to the worker's kernels warm."""


def startup_phases(log_text: str, t0_wall: float) -> dict[str, float]:
    """Seconds from ``t0_wall`` (unix time of the command) to each of `PHASES`, from the stages' run.log lines."""
    import datetime as dt

    out: dict[str, float] = {}
    for line in log_text.splitlines():
        m = LOG_LINE.match(line)
        if not m:
            continue
        stage, stamp, text = m.groups()
        t = dt.datetime.strptime(stamp, "%Y-%m-%d %H:%M:%S,%f").timestamp() - t0_wall
        for name, (who, marker) in PHASES.items():
            if name not in out and stage == who and (marker is None or marker in text):
                out[name] = round(t, 3)
    return out


def in_run_s_per_frame(update_times: list[float]) -> float | None:
    """Time per frame within one run: from the first metrics update to the last, per pair in between.

    Start-up and shutdown are outside; a stage that falls behind and catches up at the end is inside (a
    slope over the middle alone would read the catch-up burst as speed).
    """
    n = len(update_times)
    if n < 4:
        return None
    return (update_times[-1] - update_times[0]) / (n - 1)


def _stat(timings: dict[str, Any], key: str, which: str) -> float | None:
    v = (timings.get(key) or {}).get(which)
    return float(v) if v is not None else None


def run_cli(stack: Path, scene: Path, out: Path, *, workers: int, pacing: str, timeout_s: float,
            profile_dir: Path | None = None) -> dict[str, Any]:
    """One ``gelstream replay`` run; its wall time, start-up, stage CPU and RSS, latency, strain.

    With ``profile_dir``, the aggregator and the workers run under cProfile (``<stage>-<pid>.prof`` there).
    """
    cmd = [sys.executable, "-m", "gelstream", "replay", str(stack), "--out", str(out), "--overwrite",
           "--workers", str(workers), "--no-progress", "--scene", str(scene)]
    cmd += ["--max-speed"] if pacing == "max" else ["--speed", "1"]
    t0_wall, t0 = time.time(), time.perf_counter()
    w = _Watcher(out, t0)
    env = dict(os.environ)
    if profile_dir is not None:
        profile_dir.mkdir(parents=True, exist_ok=True)
        env["GELSTREAM_PROFILE_DIR"] = str(profile_dir)  # gelstream.stream.stage.PROFILE_ENV
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    w.pids["supervisor"] = proc.pid
    w.start()
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate()
        raise
    finally:
        wall = time.perf_counter() - t0
        w.stop.set()
        w.join(5)
    if proc.returncode not in (0, 3):
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{stdout[-2000:]}\n{stderr[-2000:]}")
    stop = _run_stop(out / "run.h5")
    timings = stop.get("timings") or {}
    med = _cli_timings(stdout)
    p95 = _cli_timings(stdout, "p95")
    log_text = (out / "run.log").read_text(errors="replace") if (out / "run.log").exists() else ""
    phases = startup_phases(log_text, t0_wall)
    if w.first_update_s is not None:
        phases["first_update"] = round(w.first_update_s, 3)
    hencky = [h for h in stop.get("_hencky", []) if np.isfinite(h)]
    return {
        "wall_s": wall, "startup_s": w.first_update_s, "updates": w.updates, "startup_phases": phases,
        "in_run_s_per_frame": in_run_s_per_frame(w.update_times),
        "cpu_s": dict(w.cpu), "rss_peak_bytes": dict(w.hwm),
        "latency_p50_s": _stat(timings, "latency_s", "p50") or med.get("latency"),
        "latency_p95_s": _stat(timings, "latency_s", "p95") or p95.get("latency"),
        "latency_steady_p50_s": _stat(timings, "latency_steady_s", "p50"),
        "latency_steady_p95_s": _stat(timings, "latency_steady_s", "p95"),
        "latency_steady_n": _stat(timings, "latency_steady_s", "n"),
        "piv_median_s": _stat(timings, "piv_s", "p50") or med.get("piv"),
        "stage_timings": timings, "cli_medians": med, "cli_p95": p95,
        "results": (stop.get("counts") or {}).get("results"), "reason": stop.get("reason"),
        "mean_hencky_areal": float(np.mean(hencky)) if hencky else None,
    }


# ----------------------------------------------------------------------------- references in this process


ENGINE_FRAMES = {512: 12, 1024: 12, 2048: 12}
"""Frames of the engine reference: 11 pairs, the first (cold, at full size) left out as the in-run slope leaves
out the run's first pair; with blocks of 10 the other 10 hold one block start, as in a run."""


def worker_threads(n_workers: int) -> int:
    """The PIV threads the pipeline gives each of ``n_workers`` local workers (`stream.pipeline`: cores // workers)."""
    from gelstream.stream.pipeline import _cores

    return max(1, _cores() // n_workers)


def engine_alone(stack: np.ndarray, stack_path: Path, scene_path: Path, *, threads: int) -> dict[str, Any]:
    """What one worker of the pipeline runs, on the same frames, in this process: the fair engine reference.

    The scene is the replay's (``gelstream replay STACK --scene SCENE``), passed through its JSON form as a
    worker gets it in the run's ``run_start``; the pairs go through the worker's own `PairAnalyser` as the
    source deals them (uint16 frames as read, blocks of ``stream.block_pairs``: a block's first pair without
    predictor, each next one seeded by the field before) on ``threads`` PIV threads, after the worker's
    warm-up (`analysis.warm_up`). The first pair is timed but left out of the mean.
    """
    from gelstream.analysis import warm_up
    from gelstream.commands.replay import replay_scene
    from gelstream.contract.scene import scene_from_dict
    from gelstream.stream.codec import Pair
    from gelstream.stream.dispatch import Dispatcher
    from gelstream.stream.worker import PairAnalyser

    scene = replay_scene(stack_path, scene_path=scene_path, interval_s=None)
    scene = scene_from_dict(scene.model_dump(mode="json"), origin="run_start")  # as the worker gets it
    blocks = Dispatcher(block_pairs=scene.stream.block_pairs)
    analyser = PairAnalyser(scene, threads=threads)
    warm_up()
    times, cpus, used = [], [], []
    for seq in range(1, len(stack)):
        pair = Pair(seq=seq, index=seq, time_s=0.0, wall_time=time.time(), prev_index=seq - 1, prev_time_s=0.0,
                    image=stack[seq], prev_image=stack[seq - 1] if seq == 1 else None,
                    use_predictor=not blocks.block_start(seq))
        t, c = time.perf_counter(), time.process_time()
        field, diag = analyser.analyse(pair)
        times.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)  # every thread of this process: the cores the engine keeps busy
        if field is None:
            raise RuntimeError(f"engine reference: pair {seq} failed: {diag}")
        used.append(bool(field.settings.get("predictor_used")))
    steady = times[1:] or times
    return {"s_per_pair": float(np.mean(steady)), "s_per_pair_median": float(np.median(steady)),
            "cpu_s_per_pair": float(np.mean(cpus[1:] or cpus)), "first_pair_s": times[0], "threads": threads,
            "pairs": len(steady), "use_predictor": scene.piv.use_predictor, "predictor_used": used,
            "block_pairs": scene.stream.block_pairs}


def windef_per_pair(stack: np.ndarray, n_pairs: int) -> float:
    """OpenPIV windef 64 -> 32 (overlaps 32, 16; as in tools/bench_piv.py), mean s per pair."""
    from openpiv import windef
    from openpiv.settings import PIVSettings

    times = []
    for i in range(n_pairs):
        s = PIVSettings()
        s.windowsizes, s.overlap, s.num_iterations = (64, 32), (32, 16), 2
        s.show_plot = s.save_plot = False
        a, b = stack[i].astype(np.float32), stack[i + 1].astype(np.float32)
        t = time.perf_counter()
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            windef.simple_multipass(a, b, s)
        times.append(time.perf_counter() - t)
    return float(np.mean(times))


def import_time(repeats: int = 3) -> float:
    """Median wall time of a fresh interpreter importing the stack."""
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", IMPORT_STACK], check=True, capture_output=True)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


# ----------------------------------------------------------------------------- the matrix


def bench(sizes, presets, workers, pacings, *, quick: bool, windef: bool, timeout_s: float, log=print,
          profile_dir: Path | None = None) -> dict:
    """Every (size, preset, workers, pacing) cell; returns ``{"rows": [...], "import_s": ..., ...}``."""
    lengths = QUICK_LENGTHS if quick else LENGTHS
    rows: list[dict[str, Any]] = []
    imports: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        tmpd = Path(tmp)
        for n in sizes:
            imp = import_time()  # in the same run, just before this size's pipelines
            imports.append(imp)
            log(f"fresh interpreter importing the stack: {imp:.2f} s")
            short, long_ = lengths[n]
            stack = contraction_stack(n, long_)
            ref = {"windef_s_per_pair": windef_per_pair(stack, 1 if n >= 2048 else 2) if windef else None}
            log(f"{n}²: windef 64->32 {ref['windef_s_per_pair']} s/pair" if windef else f"{n}²: (no windef)")
            paths = {}
            for k in (short, long_):
                paths[k] = tmpd / f"stack-{n}-{k}.tif"
                write_stack(paths[k], stack[:k])
            ref_threads = worker_threads(1)
            threads = sorted({ref_threads, *(worker_threads(nw) for nw in workers)})
            for preset in presets:
                eng_scene = tmpd / f"scene-{preset}-engine.toml"
                write_scene(eng_scene, preset, 1.0, paths[long_])
                eng_args = (stack[:ENGINE_FRAMES[n]], paths[long_], eng_scene)
                eng = {t: engine_alone(*eng_args, threads=t) for t in threads}
                for nw in workers:
                    sustained = None
                    for pacing in sorted(pacings):  # max first: its sustained time sets the real interval
                        interval = real_interval(eng[ref_threads]["s_per_pair"], sustained)
                        scene = tmpd / f"scene-{preset}-{interval}.toml"
                        write_scene(scene, preset, interval, paths[short])
                        cell = {"size": n, "preset": preset, "workers": nw, "pacing": pacing,
                                "use_predictor": eng[ref_threads]["use_predictor"],
                                "interval_s": interval if pacing == "real" else None, "import_s": imp,
                                "truth_hencky_per_step": float(np.log(1 - RATE)), **ref}
                        # real pacing: the long stack, so that frames read after the start-up backlog are many
                        ks = (short, long_) if pacing == "max" else (long_,)
                        tag = f"{n}-{preset}-{nw}-{pacing}"
                        runs = {k: run_cli(paths[k], scene, tmpd / f"out-{tag}-{k}", workers=nw, pacing=pacing,
                                           timeout_s=timeout_s,
                                           profile_dir=profile_dir / f"{tag}-{k}" if profile_dir else None)
                                for k in ks}
                        cell["runs"] = {str(k): r for k, r in runs.items()}
                        set_engine(cell, [eng], ref_threads)
                        summarise(cell, runs, short, long_)
                        sustained = cell.get("in_run_s_per_frame") or sustained
                        rows.append(cell)
                # the engine again after this preset's pipelines: the less disturbed of the two is the reference
                again = {t: engine_alone(*eng_args, threads=t) for t in threads}
                for cell in rows:
                    if cell["size"] == n and cell["preset"] == preset:
                        set_engine(cell, [eng, again], ref_threads)
                        summarise(cell, {int(k): r for k, r in cell["runs"].items()}, short, long_)
                        log(row_line(cell))
    return {"rows": rows, "import_s": imports, "cpus": os.cpu_count(), "rate": RATE,
            "load_avg": os.getloadavg()}


def real_interval(engine_s: float, sustained_s: float | None) -> float:
    """The real-pacing frame interval: `REAL_INTERVAL_X` x the engine, at least `REAL_INTERVAL_SUSTAINED_X` x the
    run's own sustained time at max pacing (headroom to work off the start-up backlog), at least 0.05 s."""
    return round(max(0.05, REAL_INTERVAL_X * engine_s, REAL_INTERVAL_SUSTAINED_X * (sustained_s or 0.0)), 3)


def set_engine(cell: dict[str, Any], measured: list[dict[int, dict[str, Any]]], ref_threads: int) -> None:
    """The cell's engine reference: the least disturbed of ``measured`` (before / after the pipelines).

    ``engine_s_per_pair`` is the engine on the threads a single worker gets (every core: the engine's own
    per-pair time); ``engine_worker_threads_s_per_pair`` on the threads each of the cell's workers gets.
    """
    def best(t: int) -> dict[str, Any]:
        return min((m[t] for m in measured), key=lambda e: e["s_per_pair"])

    ref, own = best(ref_threads), best(worker_threads(cell["workers"]))
    cell["engine_s_per_pair_runs"] = [m[ref_threads]["s_per_pair"] for m in measured]
    cell["engine_s_per_pair"] = ref["s_per_pair"]
    cell["engine_cpu_s_per_pair"] = ref["cpu_s_per_pair"]
    cell["engine_threads"] = ref_threads
    cell["engine_worker_threads"] = own["threads"]
    cell["engine_worker_threads_s_per_pair"] = own["s_per_pair"]
    cell["engine"] = {str(t): best(t) for t in measured[0]}


def startup_ab(size: int, rounds: int, *, workers: int = 1, log=print) -> dict[str, Any]:
    """Start-up with the stages forked (the default) and spawned as fresh interpreters, alternated in one run.

    Each round imports the stack once in a fresh interpreter, then replays a 10-frame stack of ``size``² with
    ``GELSTREAM_STAGE_START=spawn`` and with ``fork`` (in turn first); returns every start-up and phase and the
    medians against the median import.
    """
    from gelstream.stream.stage_fork import START_ENV

    out: dict[str, Any] = {"size": size, "workers": workers, "import_s": [], "fork": [], "spawn": []}
    with tempfile.TemporaryDirectory(prefix="bench-live-ab-") as tmp:
        tmpd = Path(tmp)
        write_stack(tmpd / "s.tif", contraction_stack(size, 10))
        write_scene(tmpd / "s.toml", "balanced", 0.1, tmpd / "s.tif")
        old = os.environ.get(START_ENV)
        try:
            for r in range(rounds):
                out["import_s"].append(import_time(1))
                for how in ("spawn", "fork") if r % 2 == 0 else ("fork", "spawn"):
                    os.environ[START_ENV] = how
                    run = run_cli(tmpd / "s.tif", tmpd / "s.toml", tmpd / f"o-{how}-{r}", workers=workers,
                                  pacing="max", timeout_s=120)
                    out[how].append({"startup_s": run["startup_s"], "phases": run["startup_phases"]})
                    log(f"start-up {how} round {r}: {run['startup_s']:.2f} s {run['startup_phases']}")
        finally:
            if old is None:
                os.environ.pop(START_ENV, None)
            else:
                os.environ[START_ENV] = old
    imp = float(np.median(out["import_s"]))
    for how in ("fork", "spawn"):
        s = [x["startup_s"] for x in out[how] if x["startup_s"] is not None]
        out[f"{how}_median_s"] = float(np.median(s)) if s else None
        out[f"{how}_x_import"] = out[f"{how}_median_s"] / imp if s else None
    out["import_median_s"], out["load_avg"] = imp, os.getloadavg()
    return out


def summarise(cell: dict[str, Any], runs: dict[int, dict[str, Any]], short: int, long_: int) -> None:
    """Derived numbers of one cell: sustained s/frame, ratios, per-frame CPU, latency, start-up, worker RSS.

    ``in_run_s_per_frame`` (the steady slope of the metrics updates within the long run) is the sustained
    time the targets are judged on; ``sustained_s_per_frame`` (the two-length difference) is kept beside it.
    """
    last = runs[max(runs)]
    cell["in_run_s_per_frame"] = last["in_run_s_per_frame"]
    if len(runs) == 2:
        cell["sustained_s_per_frame"] = (runs[long_]["wall_s"] - runs[short]["wall_s"]) / (long_ - short)
        cell["two_length_x_engine"] = cell["sustained_s_per_frame"] / cell["engine_s_per_pair"]
        cpu = {k: (runs[long_]["cpu_s"].get(k, 0) - runs[short]["cpu_s"].get(k, 0)) / (long_ - short)
               for k in set(runs[long_]["cpu_s"]) | set(runs[short]["cpu_s"])}
        cell["cpu_s_per_frame"] = {"source": cpu.get("source", 0.0), "aggregator": cpu.get("aggregator", 0.0),
                                   "workers": sum(v for k, v in cpu.items() if k.startswith("worker")),
                                   "supervisor": cpu.get("supervisor", 0.0)}
        # the floor the cores allow: every stage's CPU per frame spread perfectly over all cores
        cell["cpu_floor_s_per_frame"] = sum(cell["cpu_s_per_frame"].values()) / (os.cpu_count() or 1)
        cell["cpu_floor_x_engine"] = cell["cpu_floor_s_per_frame"] / cell["engine_s_per_pair"]
    steady = cell["in_run_s_per_frame"]
    if steady:
        cell["overhead_x_engine"] = steady / cell["engine_s_per_pair"]
        if cell.get("windef_s_per_pair"):
            cell["x_windef"] = cell["windef_s_per_pair"] / steady
    first = runs[min(runs)]
    cell["startup_s"] = first["startup_s"]
    cell["startup_phases"] = first["startup_phases"]
    cell["startup_x_import"] = first["startup_s"] / cell["import_s"] if first["startup_s"] else None
    cell["latency_p50_s"], cell["latency_p95_s"] = last["latency_p50_s"], last["latency_p95_s"]
    cell["latency_steady_p50_s"] = last["latency_steady_p50_s"]
    cell["latency_steady_p95_s"] = last["latency_steady_p95_s"]
    cell["latency_steady_n"] = last.get("latency_steady_n")
    piv_s = last["piv_median_s"] or cell["engine_s_per_pair"]
    cell["piv_in_pipeline_s"] = last["piv_median_s"]
    p95 = cell["latency_steady_p95_s"] or cell["latency_p95_s"]
    if p95:
        cell["latency_p95_x_piv"] = p95 / piv_s
        cell["latency_p95_x_engine"] = p95 / cell["engine_s_per_pair"]
    cell["stage_timings"] = last["stage_timings"]
    cell["worker_rss_peak_mib"] = max((v for k, v in last["rss_peak_bytes"].items() if k.startswith("worker")),
                                      default=0) / 2**20
    cell["mean_hencky_areal"] = last["mean_hencky_areal"]
    cell["reason"] = last["reason"]


def _f(x: Any, fmt: str) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, fmt)


COLUMNS = [
    ("size", "size", "d"), ("preset", "preset", "s"), ("w", "workers", "d"), ("pacing", "pacing", "s"),
    ("s/frame", "in_run_s_per_frame", ".3f"), ("2-length s/frame", "sustained_s_per_frame", ".3f"),
    ("engine s/pair", "engine_s_per_pair", ".3f"), ("x engine", "overhead_x_engine", ".2f"),
    ("x windef", "x_windef", ".1f"), ("start-up s", "startup_s", ".1f"), ("x import", "startup_x_import", ".1f"),
    ("lat p50 ms", "latency_p50", ".0f"), ("lat p95 ms", "latency_p95", ".0f"),
    ("p95 x piv", "latency_p95_x_piv", ".2f"), ("steady n", "latency_steady_n", ".0f"),
    ("CPU src/wrk/agg/sup s per frame", "cpu", "s"), ("worker RSS MiB", "worker_rss_peak_mib", ".0f"),
    ("hencky/step (truth)", "hencky", "s"),
]
"""Latency: frame read -> metrics written, over the frames read once the aggregator had worked off the start-up
backlog (``latency_steady_s``; all frames where it never caught up, as at max pacing)."""


def _cell(row: dict[str, Any], key: str, fmt: str) -> str:
    if key == "cpu":
        c = row.get("cpu_s_per_frame")
        return "n/a" if not c else "/".join(f"{c.get(k, float('nan')):.3f}"
                                            for k in ("source", "workers", "aggregator", "supervisor"))
    if key in ("latency_p50", "latency_p95"):
        x = row.get(f"latency_steady_{key[8:]}_s") or row.get(f"{key}_s")
        return _f(None if x is None else x * 1e3, fmt)
    if key == "hencky":
        return f"{_f(row.get('mean_hencky_areal'), '+.5f')} ({row['truth_hencky_per_step']:+.5f})"
    x = row.get(key)
    return _f(x, fmt) if fmt != "s" and fmt != "d" else str(x)


def row_line(row: dict[str, Any]) -> str:
    """One row of the printed table."""
    return " | ".join(_cell(row, k, f) for _, k, f in COLUMNS)


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table as Markdown (the README's)."""
    head = "| " + " | ".join(h for h, _, _ in COLUMNS) + " |"
    sep = "|" + "|".join("---:" if f not in ("s",) or k == "cpu" else "---" for _, k, f in COLUMNS) + "|"
    return "\n".join([head, sep, *("| " + row_line(r) + " |" for r in rows)])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="sanity run: 512², balanced, 1 worker, max pacing, short")
    ap.add_argument("--sizes", type=int, nargs="*", default=None, choices=SIZES)
    ap.add_argument("--presets", nargs="*", default=None, choices=PRESETS)
    ap.add_argument("--workers", type=int, nargs="*", default=None)
    ap.add_argument("--pacing", nargs="*", default=None, choices=("max", "real"))
    ap.add_argument("--no-windef", action="store_true", help="skip the OpenPIV windef reference")
    ap.add_argument("--timeout-s", type=float, default=300.0, help="per CLI run")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--profile", type=Path, default=None, metavar="DIR",
                    help="run the aggregator and workers under cProfile, .prof files in DIR (slower: not for timings)")
    ap.add_argument("--table", nargs="*", default=None, metavar="JSON",
                    help="print the Markdown table of earlier --json files (no measurement)")
    ap.add_argument("--startup-ab", type=int, default=None, metavar="ROUNDS",
                    help="only the start-up, stages forked against spawned, alternated ROUNDS times (--sizes: first)")
    args = ap.parse_args(argv)
    if args.startup_ab:
        ab = startup_ab((args.sizes or [512])[0], args.startup_ab, workers=(args.workers or [1])[0])
        print(f"start-up {ab['size']}² ({ab['workers']} worker(s)), medians over {args.startup_ab} rounds: "
              f"forked {ab['fork_median_s']:.2f} s = {ab['fork_x_import']:.2f}x import, spawned "
              f"{ab['spawn_median_s']:.2f} s = {ab['spawn_x_import']:.2f}x, import {ab['import_median_s']:.2f} s")
        if args.json:
            Path(args.json).write_text(json.dumps(ab, indent=1, default=str))
        return 0
    if args.table is not None:
        rows = [r for p in args.table for r in json.loads(Path(p).read_text())["rows"]]
        print(markdown(rows))
        return 0
    if args.quick:
        sizes, presets, workers, pacings = args.sizes or [512], args.presets or ["balanced"], args.workers or [1], \
            args.pacing or ["max"]
    else:
        sizes, presets = args.sizes or list(SIZES), args.presets or list(PRESETS)
        workers, pacings = args.workers or list(WORKERS), args.pacing or ["max", "real"]
    print(" | ".join(h for h, _, _ in COLUMNS))
    res = bench(sizes, presets, workers, pacings, quick=args.quick, windef=not args.no_windef,
                timeout_s=args.timeout_s, profile_dir=args.profile)
    print()
    print(markdown(res["rows"]))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
