"""The lattice through the pipeline against its truth: strain, boundary strain, detachment frame.

    .venv/bin/python tools/lattice_pipeline.py --scene gelstream/scenes/lattice-pinned-detach-dense.toml \\
        --seeds 0,1,2 --out DIR [--json table.json]

Each seed runs ``gelstream run`` on the scene (its ``source.seed`` replaced)
and reads ``DIR/seed<k>/run.h5``. Columns, at the last pair:

- ``cum``: measured ``hencky_areal_cum`` (Lagrangian, mean over material points);
- ``win``: the window-scale truth ``/truth/hencky_window_cum`` (0.5 ln det of
  the window-averaged deformation gradient since frame 0) averaged over the
  windows whose measured ``maps/hencky_areal_cum_field`` is finite (the same
  points), and ``win_all`` over every finite window; ``sten``: the same over the
  square the strain fit sees (``/truth/hencky_stencil_cum``), over those windows where it is finite;
- ``tri``: the old truth, the sum over pairs of the area-weighted mean of
  0.5 ln J over node triangles (``/truth/mean_areal_hencky``);
- ``bnd`` / ``area``: measured ``boundary_hencky_cum`` and the network's
  material-area strain ``/truth/area_hencky_cum``;
- detachment frame: first ``detachment`` event against ``/truth`` ``detach_frame``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import h5py
import numpy as np


def evaluate(path: Path) -> dict:
    """The table row of one run.h5."""
    with h5py.File(path, "r") as f:
        m, tr = f["metrics"], f["truth"]
        cum = m["hencky_areal_cum"][:]
        last = int(np.flatnonzero(np.isfinite(cum))[-1])
        win = tr["hencky_window_cum"][last]
        sten = tr["hencky_stencil_cum"][last] if "hencky_stencil_cum" in tr else np.full_like(win, np.nan)
        meas = f["maps/hencky_areal_cum_field"][last] if "maps/hencky_areal_cum_field" in f else None
        both = np.isfinite(win) & (np.isfinite(meas) if meas is not None else True)
        ev = f["events"][:] if "events" in f else []
        det = [int(e["frame"]) for e in ev if e["kind"].decode() == "detachment"]
        bnd = m["boundary_hencky_cum"][last] if "boundary_hencky_cum" in m else np.nan
        row = {
            "run": str(path),
            "pairs": last + 1,
            "cum": float(cum[last]),
            "win": float(np.mean(win[both])) if both.any() else float("nan"),
            "win_all": float(np.nanmean(win)) if np.isfinite(win).any() else float("nan"),
            "sten": float(np.mean(sten[sb])) if (sb := both & np.isfinite(sten)).any() else float("nan"),
            "n_windows": int(both.sum()),
            "tri": float(np.nansum(tr["mean_areal_hencky"][: last + 1])),
            "bnd": float(bnd),
            "area": float(tr["area_hencky_cum"][last]) if "area_hencky_cum" in tr else float("nan"),
            "detach_measured": det[0] if det else None,
            "detach_true": int(tr.attrs.get("detach_frame", -1)),
        }
    row["cum_vs_win_pct"] = 100 * (row["cum"] - row["win"]) / abs(row["win"]) if row["win"] else float("nan")
    row["cum_vs_sten_pct"] = 100 * (row["cum"] - row["sten"]) / abs(row["sten"]) if row["sten"] else float("nan")
    row["bnd_vs_area_pct"] = 100 * (row["bnd"] - row["area"]) / abs(row["area"]) if row["area"] else float("nan")
    return row


def _fmt(r: dict) -> str:
    d = "-" if r["detach_measured"] is None else str(r["detach_measured"])
    return (
        f"{Path(r['run']).parent.name:>10s} {r['cum']:8.4f} {r['win']:8.4f} {r['cum_vs_win_pct']:+7.1f}% "
        f"{r['sten']:8.4f} {r['cum_vs_sten_pct']:+7.1f}% "
        f"{r['tri']:8.4f} {r['bnd']:8.4f} {r['area']:8.4f} {r['bnd_vs_area_pct']:+7.1f}% {d:>5s} {r['detach_true']:>5d}"
    )


HEADER = (
    f"{'run':>10s} {'cum':>8s} {'win':>8s} {'cum-win':>8s} {'sten':>8s} {'cum-sten':>8s} {'tri':>8s}"
    f" {'bnd':>8s} {'area':>8s} {'bnd-area':>8s}"
    f" {'det':>5s} {'true':>5s}"
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", required=True)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--out", required=True)
    ap.add_argument("--json", default=None)
    ap.add_argument("--reuse", action="store_true", help="evaluate existing runs, do not run")
    a = ap.parse_args(argv)
    scene = tomllib.loads(Path(a.scene).read_text())
    rows = []
    print(HEADER)
    for seed in [int(s) for s in a.seeds.split(",")]:
        d = Path(a.out) / f"seed{seed}"
        if not a.reuse:
            d.mkdir(parents=True, exist_ok=True)
            sc = dict(scene)
            sc["source"] = {**scene["source"], "seed": seed}
            toml = d / "scene.toml"
            toml.write_text(_to_toml(sc))
            subprocess.run(
                [sys.executable, "-m", "gelstream", "run", str(toml), "--out", str(d), "--overwrite", "--workers", "1"],
                check=True,
            )
        rows.append(evaluate(d / "run.h5"))
        print(_fmt(rows[-1]), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))
    return 0


def _to_toml(d: dict, prefix: str = "") -> str:
    flat = {k: v for k, v in d.items() if not isinstance(v, dict)}
    out = [f"{k} = {json.dumps(v)}" for k, v in flat.items()]
    for k, v in d.items():
        if isinstance(v, dict):
            out.append(f"\n[{prefix}{k}]")
            out.append(_to_toml(v, prefix=f"{prefix}{k}."))
    return "\n".join(out)


if __name__ == "__main__":
    raise SystemExit(main())
