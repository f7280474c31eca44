"""Why the paper's table never depins, and what threshold scale detaches inside 30 minutes.

    flock /tmp/gelstream-bench.lock .venv/bin/python tools/sim_calibrate.py [--size 24] [--seeds 3]

Part 1 (``--forces``): the pinned scene with thresholds at infinity: the
wall-node force ratio max(|F_x|/148, |F_y|/74) over time (median, 90th
percentile, max over wall nodes) and the motor budget (events per edge).
Part 2: for each scale c the thresholds are (148 c, 74 c); the fraction of
wall nodes released and the first-release time, per seed.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from gelstream.sim.integrators import make_integrator
from gelstream.sim.scenes import TIME_UNIT_S, get_scene
from gelstream.sim.simulate import simulate
from gelstream.sim.walls import WallParams


def force_ratios(size: int, seed: int, duration: float, every: float) -> list[dict]:
    sc = get_scene("pinned", size=size, duration=duration, seed=seed, walls=WallParams(np.inf, np.inf))
    system, x0, sched = sc.build()
    integ = make_integrator(sc.integrator, system, dt=sc.dt, **sc.integrator_options())
    out = []
    for snap in simulate(system, x0, sched, t_end=duration, record_every=every, integrator=integ):
        f = system.force(snap.x)[system.was_pinned]
        r = np.maximum(np.abs(f[:, 0]) / 148.0, np.abs(f[:, 1]) / 74.0)
        out.append(
            {
                "t": snap.t,
                "q50": float(np.median(r)),
                "q90": float(np.quantile(r, 0.9)),
                "max": float(r.max()),
                "max_fx": float(np.abs(f[:, 0]).max()),
                "max_fy": float(np.abs(f[:, 1]).max()),
                "events_per_edge": snap.n_events / system.net.n_edges,
            }
        )
    return out


def release_curve(
    size: int, seed: int, scale: float, duration: float, every: float, v_scale: float | None = None
) -> dict:
    sc = get_scene(
        "pinned",
        size=size,
        duration=duration,
        seed=seed,
        walls=WallParams(f_depin_h=148.0 * scale, f_depin_v=74.0 * (scale if v_scale is None else v_scale)),
    )
    system, x0, sched = sc.build()
    n_wall = int(system.pinned.sum())
    integ = make_integrator(sc.integrator, system, dt=sc.dt, **sc.integrator_options())
    frac = [
        (snap.t, 1 - snap.n_pinned / n_wall)
        for snap in simulate(system, x0, sched, t_end=duration, record_every=every, integrator=integ)
    ]
    first = float(np.nanmin(system.depin_time)) if np.isfinite(system.depin_time).any() else None
    half = next((t for t, f in frac if f >= 0.5), None)
    return {
        "scale": scale,
        "v_scale": scale if v_scale is None else v_scale,
        "seed": seed,
        "first_release": first,
        "half_released": half,
        "final_fraction": frac[-1][1],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=24)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=6000.0)
    ap.add_argument("--scales", default="0.15,0.25,0.35,0.6")
    ap.add_argument("--v-scale", type=float, default=None, help="separate scale of the vertical threshold")
    ap.add_argument("--forces", action="store_true", help="also print the wall-force ratios of the table")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    res = {}
    if a.forces:
        res["forces"] = force_ratios(a.size, 0, a.duration, a.duration / 12)
        print("t (units)  t (s)   ratio median  q90   max   max|Fx|  max|Fy|  events/edge")
        for r in res["forces"]:
            print(
                f"{r['t']:8.0f} {r['t'] * TIME_UNIT_S:7.0f} {r['q50']:10.3f} {r['q90']:6.3f} {r['max']:6.3f}"
                f" {r['max_fx']:8.1f} {r['max_fy']:8.1f} {r['events_per_edge']:8.2f}",
                flush=True,
            )
    res["release"] = []
    for scale in (float(s) for s in a.scales.split(",")):
        for seed in range(a.seeds):
            r = release_curve(a.size, seed, scale, a.duration, 50.0, a.v_scale)
            res["release"].append(r)
            print(json.dumps(r), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
