"""Reproduce the paper's simulation trends on the calibrated scenes over several seeds; PNG plots.

    flock /tmp/gelstream-bench.lock .venv/bin/python tools/sim_reproduction.py --out DIR [--size 16] [--seeds 5]

For ``free`` and ``pinned-detach``: the cumulative areal Hencky strain (sum of
the per-snapshot area-weighted 0.5 ln J over Delaunay triangles of the nodes,
negative = contraction) and E_sim = U_stretch + U_bend against time, each seed a
line, the detachment (half of one wall's nodes let go, `sim.walls.detach_time`)
marked. Printed checks: free strain starts at once and fits a - a exp(-t / tau)
(plateau); pinned shows a stall (strain rate
before detachment) then faster contraction after it, then saturation; the
time of the E_sim peak against the detachment time.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from gelstream.sim.integrators import make_integrator
from gelstream.sim.render import mean_areal_hencky
from gelstream.sim.scenes import TIME_UNIT_S, get_scene
from gelstream.sim.simulate import simulate
from gelstream.sim.walls import detach_time


def one_run(scene: str, size: int, seed: int, duration: float, every: float) -> dict:
    sc = get_scene(scene, size=size, duration=duration, seed=seed)
    system, x0, sched = sc.build()
    nodes = np.flatnonzero(~system.net.is_phantom)
    integ = make_integrator(sc.integrator, system, dt=sc.dt, **sc.integrator_options())
    t, strain, energy, pinned = [], [], [], []
    prev, cum = None, 0.0
    for snap in simulate(system, x0, sched, t_end=duration, record_every=every, integrator=integ, motors=sc.motors):
        if prev is not None:
            cum += mean_areal_hencky(prev, snap.x, nodes=nodes)
        prev = snap.x
        t.append(snap.t * TIME_UNIT_S)
        strain.append(cum)
        energy.append(snap.energy_stretch + snap.energy_bend)
        pinned.append(snap.n_pinned)
    gone = np.isfinite(system.depin_time)
    left, right = system.net.wall_nodes()
    td = detach_time(system.depin_time, [w[system.was_pinned[w]] for w in (left, right)] if gone.any() else [])
    return {
        "detach_s": None if td is None else td * TIME_UNIT_S,
        "t_s": t,
        "strain": strain,
        "energy": energy,
        "n_pinned": pinned,
        "first_release_s": float(np.nanmin(system.depin_time) * TIME_UNIT_S) if gone.any() else None,
        "released": int(gone.sum()),
        "wall_nodes": int(system.was_pinned.sum()),
    }


def checks(scene: str, r: dict) -> dict:
    t, e, s = np.array(r["t_s"]), np.array(r["energy"]), -np.array(r["strain"])
    out = {"final_strain": float(s[-1])}
    if scene.startswith("free"):
        from scipy.optimize import curve_fit

        (a, tau), _ = curve_fit(lambda tt, a, tau: a * (1 - np.exp(-tt / tau)), t, s, p0=(s[-1], 120.0), maxfev=10000)
        out.update(
            plateau=float(a),
            tau_s=float(tau),
            first_step_strain=float(s[1]),
            fit_rms=float(np.sqrt(np.mean((a * (1 - np.exp(-t / tau)) - s) ** 2))),
        )
    else:
        tr = r["detach_s"]
        out.update(
            first_release_s=r["first_release_s"],
            detach_s=tr,
            released=r["released"],
            wall_nodes=r["wall_nodes"],
            energy_peak_s=float(t[np.argmax(e)]),
        )
        if tr is not None:
            i = int(np.searchsorted(t, tr))
            w = max(2, len(t) // 30)
            pre = (s[i - 1] - s[max(0, i - 1 - w)]) / (t[i - 1] - t[max(0, i - 1 - w)]) if i > 1 else np.nan
            post = (s[min(len(t) - 1, i + w)] - s[i - 1]) / (t[min(len(t) - 1, i + w)] - t[i - 1])
            late = (s[-1] - s[-1 - w]) / (t[-1] - t[-1 - w])
            out.update(rate_before=float(pre), rate_after=float(post), rate_late=float(late))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--size", type=int, default=16)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--duration", type=float, default=15000.0, help="time units (15000 = 30 min)")
    ap.add_argument("--scenes", default="free,pinned-detach", help="comma-separated sim scenes")
    ap.add_argument("--every", type=float, default=50.0, help="snapshot interval, time units")
    a = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {}
    for scene in a.scenes.split(","):
        runs = [one_run(scene, a.size, seed, a.duration, a.every) for seed in range(a.seeds)]
        summary[scene] = [checks(scene, r) for r in runs]
        for c in summary[scene]:
            print(scene, json.dumps({k: (round(v, 5) if isinstance(v, float) else v) for k, v in c.items()}))
        fig, ax = plt.subplots(1, 2, figsize=(10, 4))
        for seed, r in enumerate(runs):
            (ln,) = ax[0].plot(np.array(r["t_s"]) / 60, -np.array(r["strain"]), label=f"seed {seed}")
            ax[1].plot(np.array(r["t_s"]) / 60, r["energy"], color=ln.get_color())
            if r["detach_s"] is not None:
                for k in (0, 1):
                    ax[k].axvline(r["detach_s"] / 60, color=ln.get_color(), ls=":", lw=1)
        ax[0].set(xlabel="time (min)", ylabel="|cumulative areal Hencky strain|", title=f"{scene} {a.size}x{a.size}")
        ax[1].set(xlabel="time (min)", ylabel="E_sim = U_stretch + U_bend", title="E_sim (dotted: detachment)")
        ax[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / f"sim_{scene}.png", dpi=110)
        plt.close(fig)
    (out / "sim_reproduction.json").write_text(json.dumps(summary, indent=2))
    print("wrote", *(str(out / f"sim_{scene}.png") for scene in summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
