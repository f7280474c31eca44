"""The paper's simulation signatures over seeds: boundary strain, E_sim at detachment, hourglass neck, free rise.

    NUMBA_NUM_THREADS=1 .venv/bin/python tools/sim_signatures.py --scenes pinned-detach,hourglass,free-motors10 \\
        --size 24 --seeds 0,1,2,3,4 --duration-s 900 --out docs/figures [--json docs/figures/sim_signatures.json]

Per snapshot (every ``--every-s``): the boundary (area) strain 0.5 ln(A/A_0) of
the network's material area (`sim.truth.ReferenceMap`), E_sim, the wall nodes
still held, and the neck ratio: the network's height (5th-95th percentile of
node y) in the central fifth of its width over the same in the fifths next to
the walls (1: straight edges, < 1: an hourglass). Printed per seed: detachment
(half of one wall let go), the boundary strain at detachment and at the end,
the time of the E_sim maximum and whether it is localised at detachment
(within ``--peak-window-s``), the neck ratio at the end, and for free scenes the
fit a (1 - exp(-t / tau)) and the lag (first time |strain| > 5 % of the plateau).
Figures: ``sim_signatures_<scene>.png``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from gelstream.sim.integrators import make_integrator
from gelstream.sim.scenes import TIME_UNIT_S, get_scene, rescaled_scene
from gelstream.sim.simulate import simulate
from gelstream.sim.truth import ReferenceMap
from gelstream.sim.walls import detach_time


def neck_ratio(x: np.ndarray, x0: np.ndarray) -> float:
    """Height of the central fifth over the height of the fifths at the walls (reference columns)."""
    lo, hi = x0[:, 0].min(), x0[:, 0].max()
    f = (x0[:, 0] - lo) / (hi - lo)

    def height(sel):
        y = x[sel, 1]
        return float(np.percentile(y, 95) - np.percentile(y, 5))

    return height((f > 0.4) & (f < 0.6)) / (0.5 * (height(f < 0.2) + height(f > 0.8)))


def one_run(
    scene: str, size: int, seed: int, duration_s: float, every_s: float, *, spacing: float | None = None
) -> dict:
    unit = TIME_UNIT_S
    if spacing is None:
        sc = get_scene(scene, size=size, duration=duration_s / TIME_UNIT_S, seed=seed)
    else:
        sc, unit = rescaled_scene(scene, spacing, size=size, duration_s=duration_s, seed=seed)
    system, x0, sched = sc.build()
    nodes = np.flatnonzero(~system.net.is_phantom)
    rmap = ReferenceMap(x0[nodes], max_edge_px=1.5)  # lattice units here
    integ = make_integrator(sc.integrator, system, dt=sc.dt, **sc.integrator_options())
    out = {"t_s": [], "area_strain": [], "energy": [], "n_pinned": [], "neck": []}
    for snap in simulate(
        system, x0, sched, t_end=sc.duration, record_every=every_s / unit, integrator=integ, motors=sc.motors
    ):
        out["t_s"].append(snap.t * unit)
        out["area_strain"].append(0.5 * float(np.log(rmap.material_area(snap.x[nodes]) / rmap.area0)))
        out["energy"].append(snap.energy_stretch + snap.energy_bend)
        out["n_pinned"].append(snap.n_pinned)
        out["neck"].append(neck_ratio(snap.x[nodes], x0[nodes]))
    left, right = system.net.wall_nodes()
    walls = [w[system.was_pinned[w]] for w in (left, right)] if system.was_pinned.any() else []
    td = detach_time(system.depin_time, walls) if walls else None
    out["detach_s"] = None if td is None else td * unit
    gone = np.isfinite(system.depin_time)
    out["first_release_s"] = float(np.nanmin(system.depin_time) * unit) if gone.any() else None
    out["released"] = int(gone.sum())
    out["wall_nodes"] = int(system.was_pinned.sum())
    return out


def energy_peak(t: np.ndarray, e: np.ndarray, td: float, window_s: float, drop: float = 0.05) -> dict:
    """E_sim around detachment: the largest local maximum within ``window_s`` of ``td`` that is followed,
    within ``window_s``, by a fall of at least ``drop`` (relative); and the time of the steepest fall overall."""
    rel_fall = (e[:-1] - e[1:]) / np.maximum(np.abs(e[:-1]), 1e-300)
    k_fall = int(np.argmax(rel_fall)) if rel_fall.size else 0
    best = None
    for i in range(1, e.size - 1):
        if abs(t[i] - td) > window_s or not (e[i] >= e[i - 1] and e[i] >= e[i + 1]):
            continue
        after = e[(t > t[i]) & (t <= t[i] + window_s)]
        fall = (e[i] - after.min()) / abs(e[i]) if after.size else 0.0
        if fall >= drop and (best is None or e[i] > e[best[0]]):
            best = (i, fall)
    return {"steepest_fall_s": float(t[k_fall + 1]) if rel_fall.size else float("nan"),
            "steepest_fall_rel": float(rel_fall[k_fall]) if rel_fall.size else float("nan"),
            "local_peak_s": None if best is None else float(t[best[0]]),
            "local_peak_fall": None if best is None else float(best[1]),
            "local_peak_at_detach": best is not None}


def summarise(r: dict, peak_window_s: float) -> dict:
    t = np.asarray(r["t_s"])
    eps = np.asarray(r["area_strain"])
    e = np.asarray(r["energy"])
    s = {"seed": r["seed"], "detach_s": r["detach_s"], "first_release_s": r["first_release_s"],
         "released": f"{r['released']}/{r['wall_nodes']}", "final_strain": float(eps[-1]),
         "neck_end": float(r["neck"][-1]), "neck_min": float(np.min(r["neck"]))}
    k = int(np.argmax(e))
    s["e_peak_s"] = float(t[k])
    if r["detach_s"] is not None:
        td = r["detach_s"]
        i = int(np.searchsorted(t, td))
        s["strain_at_detach"] = float(eps[min(i, eps.size - 1)])
        s["strain_at_first_release"] = float(np.interp(r["first_release_s"], t, eps))
        s["e_peak_at_detach"] = bool(abs(t[k] - td) <= peak_window_s)
        s.update(energy_peak(t, e, td, peak_window_s))
        # rates: mean |d strain/dt| before detachment and in the 60 s after it
        before = (t <= td) & (t > 0)
        after = (t > td) & (t <= td + 60)
        s["rate_before_per_min"] = float(-eps[before][-1] / td * 60) if before.any() else float("nan")
        s["rate_after_per_min"] = (
            float(-(eps[after][-1] - eps[min(i, eps.size - 1)]) / (t[after][-1] - td) * 60)
            if after.any() else float("nan")
        )
    else:
        from scipy.optimize import curve_fit

        try:
            (a, tau), _ = curve_fit(lambda tt, a, tau: a * (1 - np.exp(-tt / tau)), t, -eps, p0=(-eps[-1], 120.0))
            s["plateau"], s["tau_s"] = float(a), float(tau)
        except RuntimeError:
            s["plateau"] = s["tau_s"] = float("nan")
        big = np.flatnonzero(-eps > 0.05 * -eps[-1])
        s["lag_s"] = float(t[big[0]]) if big.size else float("nan")
    return s


def plot(scene: str, runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(14, 4), constrained_layout=True)
    for r in runs:
        t = np.asarray(r["t_s"]) / 60
        (ln,) = ax[0].plot(t, -np.asarray(r["area_strain"]), label=f"seed {r['seed']}")
        ax[1].plot(t, r["energy"], color=ln.get_color())
        ax[2].plot(t, r["neck"], color=ln.get_color())
        if r["detach_s"] is not None:
            for a in ax:
                a.axvline(r["detach_s"] / 60, color=ln.get_color(), ls=":", lw=1)
    ax[0].set(xlabel="t (min)", ylabel="|boundary strain| 0.5 |ln A/A0|", title=f"{scene}: area strain")
    ax[1].set(xlabel="t (min)", ylabel="E_sim = U_s + U_b", title="E_sim (dotted: detachment)")
    ax[2].set(xlabel="t (min)", ylabel="height centre / height at walls", title="neck ratio")
    ax[0].legend(fontsize=8)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def size_series(scene: str, sizes: list[int], seeds: list[int], duration_s: float, every_s: float, out: Path) -> dict:
    """Area-strain curves of one scene at several lattice sizes (same spacing, parameters and motor density)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    res = {}
    for n, color in zip(sizes, ("C0", "C1", "C2", "C3", "C4"), strict=False):
        curves = []
        for seed in seeds:
            r = one_run(scene, n, seed, duration_s, every_s)
            curves.append(r["area_strain"])
            ax.plot(np.asarray(r["t_s"]) / 60, -np.asarray(r["area_strain"]), color=color, lw=1,
                    label=f"{n} x {n}" if seed == seeds[0] else None)
        c = np.asarray(curves)
        res[str(n)] = {"t_s": r["t_s"], "mean": c.mean(0).tolist(), "sd": c.std(0).tolist(),
                       "final_mean": float(c[:, -1].mean()), "final_sd": float(c[:, -1].std())}
        print(f"size {n}: final area strain {c[:, -1].mean():.4f} +- {c[:, -1].std():.4f} ({len(seeds)} seeds)",
              flush=True)
    ax.set(xlabel="t (min)", ylabel="|boundary strain|", title=f"{scene} at three lattice sizes")
    ax.legend()
    fig.savefig(out / "sim_sizes.png", dpi=90)
    plt.close(fig)
    return res


def spacing_series(scene: str, spacings: list[float], size: int, seeds: list[int], duration_s: float, every_s: float,
                   out: Path) -> dict:
    """Area-strain curves of the same gel on finer lattices (`sim.scenes.rescaled_scene`): the paper's red note."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), constrained_layout=True)
    res = {}
    for sp, color in zip(spacings, ("C0", "C1", "C2", "C3", "C4"), strict=False):
        n = round(size * sp)
        curves = []
        for seed in seeds:
            t0 = time.process_time()
            r = one_run(scene, n, seed, duration_s, every_s, spacing=sp)
            curves.append(r["area_strain"])
            ax.plot(np.asarray(r["t_s"]) / 60, -np.asarray(r["area_strain"]), color=color, lw=1,
                    label=f"l0/{sp:g} ({n} x {n})" if seed == seeds[0] else None)
            print(f"spacing l0/{sp:g}, {n} x {n}, seed {seed}: {time.process_time() - t0:.0f} s CPU", flush=True)
        c = np.asarray(curves)
        t = np.asarray(r["t_s"])
        m = c.mean(0)
        res[f"{sp:g}"] = {"size": n, "t_s": r["t_s"], "mean": m.tolist(), "final_mean": float(m[-1]),
                          "at_60s": float(np.interp(60.0, t, m)), "at_120s": float(np.interp(120.0, t, m))}
        print(f"spacing l0/{sp:g} ({n} x {n}): area strain at 60 s {res[f'{sp:g}']['at_60s']:.4f}, 120 s "
              f"{res[f'{sp:g}']['at_120s']:.4f}, end {c[:, -1].mean():.4f} ({len(seeds)} seeds)", flush=True)
    ax.set(xlabel="t (min)", ylabel="|boundary strain|", title=f"{scene}: the same gel at three lattice spacings")
    ax.legend()
    fig.savefig(out / "sim_spacings.png", dpi=90)
    plt.close(fig)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="pinned-detach,hourglass,free-motors10")
    ap.add_argument("--size", type=int, default=24)
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--duration-s", type=float, default=900.0)
    ap.add_argument("--every-s", type=float, default=5.0)
    ap.add_argument("--peak-window-s", type=float, default=30.0)
    ap.add_argument("--out", required=True)
    ap.add_argument("--json", default=None)
    ap.add_argument("--sizes", default=None, help="e.g. 16,24,32: strain curves of --size-scene at these sizes")
    ap.add_argument("--size-scene", default="free-motors10")
    ap.add_argument("--spacings", default=None,
                    help="e.g. 1,1.25,1.5: the same gel (--size sites at l0) on lattices this much finer, --size-scene")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {}
    if a.spacings:
        result["spacings"] = spacing_series(a.size_scene, [float(x) for x in a.spacings.split(",")], a.size,
                                            [int(s) for s in a.seeds.split(",")], a.duration_s, a.every_s, out)
        if a.json:
            Path(a.json).write_text(json.dumps(result))
        return 0
    if a.sizes:
        result["sizes"] = size_series(a.size_scene, [int(n) for n in a.sizes.split(",")],
                                      [int(s) for s in a.seeds.split(",")], a.duration_s, a.every_s, out)
        if a.json:
            Path(a.json).write_text(json.dumps(result))
        return 0
    for scene in a.scenes.split(","):
        runs, rows = [], []
        for seed in [int(s) for s in a.seeds.split(",")]:
            r = one_run(scene, a.size, seed, a.duration_s, a.every_s)
            r["seed"] = seed
            runs.append(r)
            rows.append(summarise(r, a.peak_window_s))
            print(scene, json.dumps(rows[-1]), flush=True)
        plot(scene, runs, out / f"sim_signatures_{scene}.png")
        result[scene] = {"size": a.size, "duration_s": a.duration_s, "rows": rows,
                         "series": [{k: r[k] for k in ("seed", "t_s", "area_strain", "energy", "neck")} for r in runs]}
        if a.json:
            Path(a.json).write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
