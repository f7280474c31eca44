"""Numbers and figure of docs/numerics.md, "order metrics": what cos2theta, q_abs and nematic_order measure.

    .venv/bin/python -m gelstream.tools.order_note [--out docs/figures/order_metrics] [--json OUT.json]

Panels, for N = 400 windows whose principal directions are spread (Gaussian,
SD ``s``) about a mean axis ``phi``:

(a) against the spread at phi = 0; (b) against the mean axis at s = 0.1 rad;
(c) through PIV: textured frames warped by an isotropic contraction (no true
direction), the three metrics per step against their noise floor.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from gelstream.analysis.order import strain_order
from gelstream.tools import figstyle as fs

N = 400


def _fields(phi: float, s: float, rng: np.random.Generator, mag: float = 0.01):
    th = phi + rng.normal(0, s, N)
    return mag * np.cos(2 * th), np.zeros(N), 0.5 * mag * np.sin(2 * th)


def sweep(seed: int = 0) -> dict[str, list[dict[str, float]]]:
    """The three metrics against the spread and against the mean axis (mean of 20 draws each)."""
    rng = np.random.default_rng(seed)
    out: dict[str, list[dict[str, float]]] = {"spread": [], "axis": []}
    for s in np.linspace(0, 1.5, 16):
        o = [strain_order(*_fields(0.0, s, rng)) for _ in range(20)]
        out["spread"].append({"s_rad": float(s), **_mean(o)})
    for phi in np.linspace(0, np.pi / 2, 19):
        o = [strain_order(*_fields(phi, 0.1, rng)) for _ in range(20)]
        out["axis"].append({"phi_deg": float(np.degrees(phi)), **_mean(o)})
    return out


def _mean(o) -> dict[str, float]:
    c = [x.cos2theta for x in o]
    return {"cos2theta": float(np.mean(c)), "cos2theta_sd": float(np.std(c)),
            "q_abs": float(np.mean([x.q_abs for x in o])),
            "nematic_order": float(np.mean([x.nematic_order for x in o])), "floor": float(o[0].noise_floor)}


def through_piv(n_frames: int = 6) -> list[dict[str, float]]:
    """Isotropic contraction of a warped texture through the balanced PIV preset: no true direction."""
    from gelstream.analysis.noise import anisotropy_floor, piv_noise_px
    from gelstream.analysis.piv import piv
    from gelstream.analysis.strain import strain_field
    from gelstream.tests.strain_truth import CASES, warped_sequence

    frames = warped_sequence(CASES["isotropic"], n_frames, size=384)
    rows = []
    for i in range(1, n_frames):
        f = piv(frames[i - 1], frames[i], preset="balanced")
        st = strain_field(f)
        noise = piv_noise_px(f.u, f.v, f.valid)
        floor = anisotropy_floor(noise, float(np.mean(f.spacing_px)), 3)
        for name, fl in (("no floor (1e-6)", 1e-6), ("noise floor", floor)):
            o = strain_order(st.exx, st.eyy, st.exy, anisotropy_floor=fl)
            rows.append({"step": i, "floor_kind": name, "floor": fl, "piv_noise_px": noise, "cos2theta": o.cos2theta,
                         "q_abs": o.q_abs, "nematic_order": o.nematic_order, "noise_floor": o.noise_floor,
                         "n_directed": o.n_directed, "n_excluded": o.n_no_direction})
    return rows


def figure(data: dict, piv_rows: list[dict], out: Path) -> list[Path]:
    """The three-panel figure."""
    fig, axes = fs.figure(3, 1, width_in=11.0, height_in=3.6)
    names = ("cos2theta", "q_abs", "nematic_order")
    sp = data["spread"]
    x = [r["s_rad"] for r in sp]
    for j, n in enumerate(names):
        axes[0].plot(x, [r[n] for r in sp], **fs.series_style(run=j, quantity=j, markers=True), label=fs.label(n))
    fs.noise_floor(axes[0], sp[0]["floor"], label="floor sqrt(π/4N) of random directions")
    axes[0].set_xlabel("spread of the principal directions, SD (rad)")
    axes[0].set_ylabel("order metric (1)")
    axes[0].set_title("(a) against the spread, mean axis along x")
    fs.legend(axes[0], outside=False, fontsize=6.5)
    ax = data["axis"]
    x = [r["phi_deg"] for r in ax]
    for j, n in enumerate(names):
        axes[1].plot(x, [r[n] for r in ax], **fs.series_style(run=j, quantity=j, markers=True), label=fs.label(n))
    axes[1].fill_between(x, [r["cos2theta"] - r["cos2theta_sd"] for r in ax],
                         [r["cos2theta"] + r["cos2theta_sd"] for r in ax], color=fs.run_color(0), alpha=0.15,
                         label="cos 2θ ± SD over draws")
    axes[1].set_xlabel("mean principal axis φ (degrees from x)")
    axes[1].set_ylabel("order metric (1)")
    axes[1].set_title("(b) against the mean axis, spread 0.1 rad")
    fs.legend(axes[1], outside=False, fontsize=6.5)
    for j, n in enumerate(names):
        for k, kind in enumerate(("no floor (1e-6)", "noise floor")):
            rows = [r for r in piv_rows if r["floor_kind"] == kind]
            axes[2].plot([r["step"] for r in rows], [r[n] for r in rows], **fs.series_style(run=j, quantity=k),
                         marker="o", ms=3, label=f"{fs.label(n)}, {kind}")
    fs.noise_floor(axes[2], float(np.median([r["noise_floor"] for r in piv_rows])), label="floor sqrt(π/4N)")
    axes[2].set_xlabel("step of an isotropic 1 % contraction (PIV, balanced)")
    axes[2].set_ylabel("order metric (1)")
    axes[2].set_title("(c) through PIV: no true direction")
    fs.legend(axes[2], fontsize=6)
    return fs.save(fig, out, formats=("png",))


def main(argv: list[str] | None = None) -> int:
    """Print the tables, write the figure and optionally JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figures/order_metrics"))
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    data = sweep()
    piv_rows = through_piv()
    for key, rows in (*data.items(), ("piv", piv_rows)):
        print(f"## {key}")
        for r in rows:
            print({k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()})
    print("wrote", ", ".join(str(p) for p in figure(data, piv_rows, a.out)))
    if a.json:
        a.json.write_text(json.dumps({**data, "piv": piv_rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
