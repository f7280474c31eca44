"""The lattice through the pipeline against its truth: strain, boundary strain, detachment frame.

    .venv/bin/python tools/lattice_pipeline.py --scene gelstream/scenes/lattice-pinned-long.toml \\
        --seeds 0,1,2 --out DIR [--json table.json] [--reuse]

Each seed runs ``gelstream run`` on the scene (its ``source.seed`` replaced)
and reads ``DIR/seed<k>/run.h5``. Then the run's own PIV fields and frames
(``/piv``, ``/frames/image``) are replayed through the same `OnlineAnalysis`
in this process, only to learn which material points the measured mean
averages at every pair (the gel's interior, from the segmentation); the
replayed ``hencky_areal_cum`` must equal the stored one (``replay`` column:
its largest difference). Columns, at the last pair:

- ``cum``: measured ``hencky_areal_cum`` (Lagrangian; each pair's mean step
  over the interior points, summed);
- ``truth``: the window-scale truth ``/truth/hencky_window_cum`` (0.5 ln det
  of the window-averaged deformation gradient since frame 0) accumulated the
  same way: each pair's mean change over the very points the measurement
  averaged at that pair, summed;
- ``win``: the earlier comparison, the final window truth averaged over every
  window where the measured ``maps/hencky_areal_cum_field`` is finite (a
  different point set: it includes the gel's edge windows);
- ``bnd`` / ``outline``: measured ``boundary_hencky_cum`` and the truth of the
  area inside the gel's outline ``/truth/outline_hencky_cum`` (untorn
  material, holes filled); ``area``: the network's material area
  ``/truth/area_hencky_cum`` (also counts torn strands to wall nodes);
- detachment frame: first ``detachment`` event against ``/truth`` ``detach_frame`` (``true``: half of
  one wall's nodes released) and ``detach_frame_edge`` (``edge``: the gel's edge visibly off a wall,
  its median node >= 6 px; -1 where the run predates it or it never happens) and ``detach_frame_outline``
  (``outl``: the outline's median row 6 px further from a wall than at the first frame);
- ``unf``: the pairs flagged ``unfollowed_pair`` (the PIV did not follow the outline's motion;
  `gelstream.analysis.outline_motion`), from the replay; ``cum_f`` / ``truth_f``: the measured and
  the true accumulation over the followed pairs only (what the pipeline says it measured);
- ``cum_tf`` / ``truth_tf``: the same analysis fed the TRUE displacement (``/truth/u``, ``/truth/v`` on the
  PIV grid) instead of the PIV's, against the window truth on its own points: the error left once the PIV is
  perfect (the analysis and the truth's definition), so ``cum`` - ``cum_tf`` is the PIV's share.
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


def replay_points(path: Path, metrics: dict | None = None, *, true_field: bool = False) -> dict:
    """Replay a run's PIV fields and frames through `OnlineAnalysis` (its scene's ``[metrics]`` updated by ``metrics``).

    ``true_field``: replay the TRUE displacement (``/truth/u``, ``/truth/v`` on the PIV grid; NaN and not
    valid outside the gel) instead of the PIV's: what the analysis makes of a perfect PIV.

    Returns ``masks`` (each pair's point mask), the replayed ``cum``, ``unfollowed`` (each pair's
    ``unfollowed_pair``, NaN: not judged), ``bnd`` (``boundary_hencky_cum``) and ``detach`` (the first
    ``detachment`` event's frame, None).
    """
    from gelstream.analysis.vectorfield import VectorField
    from gelstream.stream.analysis_core import online_from_scene
    from gelstream.stream.scene import scene_from_dict

    with h5py.File(path, "r") as f:
        doc = json.loads(f.attrs["scene"])
        if metrics:
            doc["metrics"] = {**doc.get("metrics", {}), **metrics}
        scene = scene_from_dict(doc)
        oa = online_from_scene(scene, interval_s=scene.interval_s)
        masks: list[np.ndarray | None] = []
        lag = oa._lag  # the Lagrangian accumulator: its point mask is what the measured mean averages
        add = lag.add

        def spy(field, strain, *, point_mask=None):
            masks.append(None if point_mask is None else np.array(point_mask, bool))
            return add(field, strain, point_mask=point_mask)

        lag.add = spy
        x, y = f["piv/x"][:], f["piv/y"][:]
        img_index = list(f["frames/image_index"][:])
        cum, unfollowed, bnd, detach = [], [], [], []
        if len(img_index) and img_index[0] < f["frames/index"][0]:  # the first frame, as the aggregator shows it
            oa.observe_frame(f["frames/image"][0], index=int(img_index[0]))
        for t, (index, time_s) in enumerate(zip(f["frames/index"][:], f["frames/time_s"][:], strict=True)):
            if true_field:
                u, v = f["truth/u"][t], f["truth/v"][t]
                ok = np.isfinite(u) & np.isfinite(v)
                field = VectorField(x=x, y=y, u=u, v=v, valid=ok, quality=ok.astype(np.float32))
            else:
                field = VectorField(x=x, y=y, u=f["piv/u"][t], v=f["piv/v"][t],
                                    valid=f["piv/valid"][t].astype(bool), quality=f["piv/quality"][t])
            image = f["frames/image"][img_index.index(index)] if index in img_index else None
            up = oa.update(field, image, index=int(index), time_s=float(time_s))
            cum.append(up.metrics["hencky_areal_cum"])
            unfollowed.append(up.metrics["unfollowed_pair"])
            bnd.append(up.metrics["boundary_hencky_cum"])
            detach += [int(e.frame) for e in up.events if e.kind == "detachment"]
    return {"masks": masks, "cum": np.array(cum), "unfollowed": np.array(unfollowed), "bnd": np.array(bnd),
            "detach": detach[0] if detach else None}


def truth_on_points(win: np.ndarray, masks: list[np.ndarray | None], skip: np.ndarray | None = None) -> np.ndarray:
    """The window truth accumulated as the measurement is: each pair's mean change over its points, summed.

    ``skip``: pairs whose step is left out (the unfollowed pairs), bool per pair.
    """
    total, out = 0.0, []
    prev = np.zeros_like(win[0])
    for t, m in enumerate(masks):
        step = win[t] - prev
        sel = np.isfinite(step) if m is None else (m & np.isfinite(step))
        if sel.any() and not (skip is not None and skip[t]):
            total += float(np.mean(step[sel]))
        out.append(total)
        prev = np.where(np.isfinite(win[t]), win[t], prev)
    return np.array(out)


def evaluate(path: Path, metrics: dict | None = None) -> dict:
    """The table row of one run.h5 (``metrics``: `replay_points`'s; then bnd and detachment are the replay's)."""
    rp = replay_points(path, metrics)
    masks, replayed, unfollowed = rp["masks"], rp["cum"], rp["unfollowed"]
    tf = replay_points(path, metrics, true_field=True)
    with h5py.File(path, "r") as f:
        m, tr = f["metrics"], f["truth"]
        cum = m["hencky_areal_cum"][:]
        last = int(np.flatnonzero(np.isfinite(cum))[-1])
        wins = tr["hencky_window_cum"][:]
        win = wins[last]
        meas = f["maps/hencky_areal_cum_field"][last] if "maps/hencky_areal_cum_field" in f else None
        both = np.isfinite(win) & (np.isfinite(meas) if meas is not None else True)
        ev = f["events"][:] if "events" in f else []
        det = [int(e["frame"]) for e in ev if e["kind"].decode() == "detachment"]
        bnd = m["boundary_hencky_cum"][last] if "boundary_hencky_cum" in m else np.nan
        on_pts = truth_on_points(wins, masks)
        skip = unfollowed[: last + 1] == 1
        if metrics:  # the replay's own measurement (its points are those of the changed segmentation)
            cum = np.asarray(replayed, np.float64)
        steps = np.diff(np.concatenate([[0.0], cum[: last + 1]]))
        stored = m["unfollowed_pair"][: last + 1] if "unfollowed_pair" in m else None
        row = {
            "run": str(path),
            "pairs": last + 1,
            "cum": float(cum[last]),
            "truth": float(on_pts[last]),
            "n_points": int(masks[last].sum()) if masks[last] is not None else -1,
            "replay_max_diff": float(np.nanmax(np.abs(replayed[: last + 1] - m["hencky_areal_cum"][: last + 1]))),
            "win": float(np.mean(win[both])) if both.any() else float("nan"),
            "bnd": float(bnd),
            "outline": float(tr["outline_hencky_cum"][last]) if "outline_hencky_cum" in tr else float("nan"),
            "area": float(tr["area_hencky_cum"][last]) if "area_hencky_cum" in tr else float("nan"),
            "detach_measured": det[0] if det else None,
            "detach_true": int(tr.attrs.get("detach_frame", -1)),
            "detach_true_edge": int(tr.attrs.get("detach_frame_edge", -1)),
            "detach_true_outline": int(tr.attrs.get("detach_frame_outline", -1)),
            "replay_metrics": metrics or {},
            "bnd_replay": float(rp["bnd"][last]),
            "detach_replay": rp["detach"],
            "unfollowed_pairs": [int(i) for i in np.flatnonzero(skip)],
            "unfollowed_stored_agrees": None if stored is None else bool(np.array_equal(stored == 1, skip)),
            "cum_followed": float(np.nansum(steps[~skip])),
            "truth_followed": float(truth_on_points(wins, masks, skip)[last]),
            "cum_true_field": float(tf["cum"][last]),
            "truth_true_field": float(truth_on_points(wins, tf["masks"])[last]),
        }
    if metrics:
        row.update(bnd=float(rp["bnd"][row["pairs"] - 1]), detach_measured=rp["detach"])
    for a, b in (("cum", "truth"), ("cum", "win"), ("bnd", "outline"), ("bnd", "area"),
                 ("cum_followed", "truth_followed"), ("cum_true_field", "truth_true_field")):
        row[f"{a}_vs_{b}_pct"] = 100 * (row[a] - row[b]) / abs(row[b]) if row[b] else float("nan")
    return row


def _fmt(r: dict) -> str:
    d = "-" if r["detach_measured"] is None else str(r["detach_measured"])
    return (
        f"{Path(r['run']).parent.name:>8s} {r['cum']:8.4f} {r['truth']:8.4f} {r['cum_vs_truth_pct']:+7.1f}% "
        f"{r['win']:8.4f} {r['cum_vs_win_pct']:+7.1f}% {r['bnd']:8.4f} {r['outline']:8.4f} "
        f"{r['bnd_vs_outline_pct']:+7.1f}% {r['area']:8.4f} {r['bnd_vs_area_pct']:+7.1f}% {d:>5s} "
        f"{r['detach_true']:>5d} {r['detach_true_edge']:>5d} {r['detach_true_outline']:>5d} {r['n_points']:>4d} "
        f"{r['replay_max_diff']:8.1e} "
        f"{len(r['unfollowed_pairs']):>3d} "
        f"{r['cum_followed']:8.4f} {r['truth_followed']:8.4f} {r['cum_followed_vs_truth_followed_pct']:+7.1f}% "
        f"{r['cum_true_field']:8.4f} {r['truth_true_field']:8.4f} {r['cum_true_field_vs_truth_true_field_pct']:+7.1f}%"
    )


HEADER = (
    f"{'run':>8s} {'cum':>8s} {'truth':>8s} {'cum-tru':>8s} {'win':>8s} {'cum-win':>8s} {'bnd':>8s} {'outline':>8s}"
    f" {'bnd-out':>8s} {'area':>8s} {'bnd-area':>8s} {'det':>5s} {'true':>5s} {'edge':>5s} {'outl':>5s} {'npts':>4s}"
    f" {'replay':>8s}"
    f" {'unf':>3s}"
    f" {'cum_f':>8s} {'truth_f':>8s} {'f-diff':>8s} {'cum_tf':>8s} {'truth_tf':>8s} {'tf-diff':>8s}"
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", required=True)
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--out", required=True)
    ap.add_argument("--json", default=None)
    ap.add_argument("--reuse", action="store_true", help="evaluate existing runs, do not run")
    ap.add_argument("--replay-metrics", default="", help="KEY=VALUE,... scene [metrics] for the replay: the bnd "
                    "and detachment columns are then the replay's (e.g. segmentation_smooth_px=6)")
    a = ap.parse_args(argv)
    scene = tomllib.loads(Path(a.scene).read_text())
    metrics = {k: json.loads(v) for k, v in (kv.split("=", 1) for kv in a.replay_metrics.split(",") if kv)}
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
        rows.append(evaluate(d / "run.h5", metrics))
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
