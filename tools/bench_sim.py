"""Benchmark of the lattice simulator: the integrator table, the 40x40 long run, rendering speed.

Run under the shared lock (its holds are bounded: the CLI row can stop itself and report how far it got):

    flock LOCK timeout 300 .venv/bin/python tools/bench_sim.py [--json out.json]
    flock LOCK timeout 300 .venv/bin/python tools/bench_sim.py --skip-table --skip-long --cli --cli-timeout-s 240

Integrator table: from a pre-loaded state (``--warm`` time units of the
pinned scene), each method integrates the same ``--span`` with the same
motor events; position error = RMS over snapshots (every time unit) and
nodes of |x - x_ref|, divided by the RMS displacement of the reference over
the span; energy error = RMS of E - E_ref over the RMS change of E_ref.
Reference: explicit Euler at dt = 1e-4. Cost = wall seconds per simulated
time unit; speed = reference cost / cost, all measured in this one run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from collections import deque

import numpy as np

from gelstream.sim.integrators import make_integrator
from gelstream.sim.motors import MotorSchedule
from gelstream.sim.render import Renderer
from gelstream.sim.scenes import get_scene
from gelstream.sim.simulate import simulate

ROWS = [
    ("explicit_euler", 1e-4, {}),
    ("explicit_euler", 5e-4, {}),
    ("backward_euler", 0.5, {}),
    ("backward_euler", 0.25, {}),
    ("backward_euler", 0.125, {}),
    ("backward_euler", 0.25, {"dt_max": 4.0}),
    ("bdf2", 0.25, {}),
    ("bdf2", 0.125, {}),
]


def _run(system0, x0, sched, span, method, dt, opts, motors=None):
    s = system0.copy()
    integ = make_integrator(method, s, dt=dt, **opts)
    t = time.perf_counter()
    snaps = list(simulate(s, x0, sched, t_end=span, record_every=1.0, integrator=integ, motors=motors))
    wall = time.perf_counter() - t
    return np.array([a.x for a in snaps]), np.array([a.energy_stretch + a.energy_bend for a in snaps]), wall, integ


def integrator_table(size: int, warm: float, span: float, seed: int, scene: str = "pinned") -> list[dict]:
    sc = get_scene(scene, size=size, duration=warm + span, seed=seed)
    system, x0, sched = sc.build()
    pre = list(
        simulate(
            system, x0, sched, t_end=warm, record_every=warm, integrator="backward_euler", dt=0.125, motors=sc.motors
        )
    )
    xw = pre[-1].x
    m = sched.times >= warm
    short = MotorSchedule(sched.times[m] - warm, sched.edges[m])
    rows = []
    xr = er = None
    for method, dt, opts in ROWS:
        x, e, wall, integ = _run(system, xw, short, span, method, dt, opts, sc.motors)
        if xr is None:
            xr, er, ref_cost = x, e, wall / span
        disp = np.sqrt(np.mean(np.sum((xr[-1] - xw) ** 2, 1)))
        rows.append(
            {
                "method": method,
                "dt": dt,
                **({"dt_max": opts["dt_max"]} if "dt_max" in opts else {}),
                "cost_s_per_unit": wall / span,
                "pos_err": float(np.sqrt(np.mean(np.sum((x - xr) ** 2, 2))) / disp),
                "energy_err": float(np.sqrt(np.mean((e - er) ** 2)) / np.sqrt(np.mean((er - er[0]) ** 2))),
                "speed_vs_ref": ref_cost / (wall / span),
                "steps": integ.stats["steps"],
                "factorisations": integ.stats.get("factorisations", 0),
            }
        )
        print(_fmt(rows[-1]), flush=True)
    return rows


def _fmt(r: dict) -> str:
    name = r["method"] + (f" (dt_max {r['dt_max']:g})" if "dt_max" in r else "")
    return (
        f"{name:30s} {r['dt']:>8g} {r['cost_s_per_unit']:>12.4f} {r['pos_err']:>9.4f} {r['energy_err']:>9.4f}"
        f" {r['speed_vs_ref']:>9.1f} {r['steps']:>7d} {r['factorisations']:>6d}"
    )


def long_run(size: int, duration: float, seed: int, scene: str) -> dict:
    sc = get_scene(scene, size=size, duration=duration, seed=seed)
    system, x0, sched = sc.build()
    integ = make_integrator(sc.integrator, system, dt=sc.dt, **sc.integrator_options())
    t = time.perf_counter()
    last = deque(
        simulate(system, x0, sched, t_end=duration, record_every=duration / 30, integrator=integ, motors=sc.motors),
        maxlen=1,
    )[0]
    wall = time.perf_counter() - t
    gone = np.isfinite(system.depin_time)
    return {
        "scene": scene,
        "size": size,
        "duration": duration,
        "wall_s": wall,
        "dt": sc.dt,
        "dt_max": sc.dt_max,
        "n_nodes": system.n_nodes,
        "events": last.n_events,
        "released": int(gone.sum()),
        "first_release_t": float(np.nanmin(system.depin_time)) if gone.any() else None,
        **integ.stats,
    }


def cli_run(scene: str, duration_s: float | None, *, pythonpath: str | None = None,
            timeout_s: float | None = None) -> dict:
    """Time ``gelstream sim SCENE --out TMP`` itself (defaults unless ``duration_s``): wall and CPU seconds.

    The child is the command a user types (a fresh interpreter: imports and numba's cached kernels included),
    with its progress bar read from stderr; the load average before and after is recorded (a shared machine's
    wall time measures its queue too). With ``timeout_s`` the child is stopped after that many seconds and the
    row says how many simulated seconds it reached (``finished`` False), so a run cut by the heavy lock's
    5 minutes still reports something.
    """
    env = None if pythonpath is None else {**os.environ, "PYTHONPATH": pythonpath}
    with tempfile.TemporaryDirectory() as tmp:
        # numba compiles the kernels once per checkout (cache=True): a 1-s run first, so both sides time the run
        warm = [sys.executable, "-m", "gelstream", "sim", scene, "--out", f"{tmp}/warm", "--no-progress", "--size", "8",
                "--duration-s", "1"]
        subprocess.run(warm, check=True, stdout=subprocess.DEVNULL, env=env)
        cmd = [sys.executable, "-m", "gelstream", "sim", scene, "--out", tmp + "/run"]
        if duration_s is not None:
            cmd += ["--duration-s", str(duration_s)]
        load0 = os.getloadavg()[0]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        with tempfile.TemporaryFile("w+") as err:
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env)
            try:
                code = proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()  # our own child, by its handle
                code = proc.wait()
            wall = time.perf_counter() - t
            err.seek(0)
            text = err.read()
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    bars = re.findall(r"(\d+)/(\d+) simulated s", text)
    finished = code == 0
    if code != 0 and not bars:
        raise RuntimeError(f"{' '.join(cmd[1:])} failed ({code}): {text[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"scene": scene, "duration_s": duration_s, "wall_s": wall, "cpu_s": cpu, "cmd": " ".join(cmd[1:]),
            "code": pythonpath or "this checkout", "finished": finished,
            "reached_s": float(bars[-1][0]) if bars else None, "total_s": float(bars[-1][1]) if bars else None,
            "load_before": load0, "load_after": os.getloadavg()[0]}


def render_fps(size: int, px: int, n: int = 30) -> dict:
    sc = get_scene("pinned", size=size)
    system, x0, _ = sc.build()
    r = Renderer(system.net, shape=(px, px), seed=0)
    r.render(x0)
    t = time.perf_counter()
    for i in range(n):
        r.render(x0 + 1e-3 * i)
    wall = time.perf_counter() - t
    return {"px": px, "frames": n, "fps": n / wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=40)
    ap.add_argument("--warm", type=float, default=200.0, help="pre-loading span, time units")
    ap.add_argument("--span", type=float, default=20.0, help="compared span, time units")
    ap.add_argument("--long-duration", type=float, default=15000.0)
    ap.add_argument("--skip-long", action="store_true")
    ap.add_argument("--table-scenes", default="pinned", help="comma-separated scenes of the integrator table")
    ap.add_argument("--skip-table", action="store_true", help="no integrator table (e.g. only --cli)")
    ap.add_argument("--cli", action="store_true", help="also time `gelstream sim pinned-detach` (the CLI path)")
    ap.add_argument("--cli-duration-s", type=float, default=None, help="its --duration-s (default: the scene's)")
    ap.add_argument("--cli-before", default=None,
                    help="also time the CLI of another checkout, side by side: a folder holding it as gelstream/ "
                    "(put first on PYTHONPATH)")
    ap.add_argument("--cli-timeout-s", type=float, default=None,
                    help="stop the CLI run after this many seconds and report the simulated seconds it reached "
                    "(under the heavy lock's 5 minutes: e.g. 240)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", default=None, help="write the results here")
    a = ap.parse_args(argv)
    out = {}
    for scene in [] if a.skip_table else a.table_scenes.split(","):
        print(
            f"integrators, {a.size}x{a.size} {scene}, span {a.span:g} after {a.warm:g} units "
            "(reference: explicit_euler dt=1e-4)"
        )
        print(
            f"{'method':30s} {'dt':>8s} {'s/unit':>12s} {'pos_err':>9s} {'E_err':>9s} {'speed':>9s} {'steps':>7s}"
            f" {'facts':>6s}"
        )
        rows = integrator_table(a.size, a.warm, a.span, a.seed, scene)
        out["integrators" if scene == "pinned" else f"integrators_{scene}"] = rows
    fps = render_fps(a.size, 1024)
    out["render"] = fps
    print(f"render {fps['px']}^2: {fps['fps']:.1f} frames/s")
    if not a.skip_long:
        for scene in ("pinned", "pinned-detach"):
            lr = long_run(a.size, a.long_duration, a.seed, scene)
            out.setdefault("long", []).append(lr)
            print(
                f"long run {scene} {a.size}x{a.size}, {a.long_duration:g} units: {lr['wall_s']:.1f} s wall "
                f"({lr['steps']} steps, {lr['factorisations']} factorisations, {lr['events']} motor events, "
                f"{lr['released']} wall nodes released, first at t={lr['first_release_t']})",
                flush=True,
            )
    if a.cli:
        for key, path in (("cli_before", a.cli_before), ("cli", None)):
            if key == "cli_before" and path is None:
                continue
            c = cli_run("pinned-detach", a.cli_duration_s, pythonpath=path, timeout_s=a.cli_timeout_s)
            out[key] = c
            done = "finished" if c["finished"] else f"STOPPED at {c['reached_s']:g}/{c['total_s']:g} simulated s"
            print(f"{key} ({c['code']}) `{c['cmd']}`: {done}, {c['wall_s']:.1f} s wall, {c['cpu_s']:.1f} s CPU "
                  f"(load average {c['load_before']:.1f} -> {c['load_after']:.1f})", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
