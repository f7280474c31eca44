"""Whether a set of runs reproduces the paper's four findings, and whether the report's table matches the files.

    python -m gelstream.tools.paper_findings REPORT_DIR [--json OUT.json]

Reads ``REPORT_DIR/summary.json`` (written by ``gelstream report``; conditions
must include ``free`` and ``pinned``, i.e. ``--group-by boundary``) and the
run files it names, and prints:

1. checks of the table: each run's ``final_field`` against the last
   ``/metrics/hencky_areal_cum`` of its run.h5 (must be equal), against the
   truth (summed ``/truth/mean_areal_hencky``), the detachment time against the
   truth's ``detach_frame``, the field stall time against the same detector on
   the true strain series;
2. the findings: longer stall in pinned gels (field and boundary strain), a
   larger variance of C(t) (``cos2theta``) in pinned gels during contraction,
   a higher ``q_abs`` in pinned gels during contraction, kurtosis bursts in
   pinned gels and low, decaying kurtosis in free gels — each with the
   numbers and the tests on runs (Mann-Whitney of per-run values; the
   pooled-frame Levene and the per-run block bootstrap);
3. the kurtosis for both field choices (accumulated, per step), recomputed
   offline from the stored maps over the same mask with the same SNR guard.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from scipy import stats as sps

from gelstream.analysis.intermittency import CorrelationHistory
from gelstream.analysis.noise import hencky_step_noise_sd
from gelstream.analysis.stats import mann_whitney

from .report_data import count_bursts


def _get(d: dict, k: str) -> float:
    v = d.get(k)
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def table_checks(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """Per run: the table's numbers against run.h5 and the truth."""
    out = []
    for path, v in summary["runs"].items():
        with h5py.File(path, "r", libver="latest", swmr=True) as f:
            cum = f["metrics/hencky_areal_cum"][:]
            t = f["frames/time_s"][:]
            idx = f["frames/index"][:]
            last = float(cum[np.isfinite(cum)][-1])
            df = int(f["truth"].attrs.get("detach_frame", -1)) if "truth" in f else -1
            win = _last(f, "truth/hencky_window_cum_mean")  # lattice: the window-scale truth of the field strain
            area = _last(f, "truth/area_hencky_cum")  # lattice: the material-area truth of the boundary strain
            bnd = _last(f, "metrics/boundary_hencky_cum")
        row = {"run": v["run"], "condition": v["condition"], "final_field_table": _get(v, "final_field"),
               "final_field_h5": last, "table_equals_h5": bool(_get(v, "final_field") == last),
               "final_truth": _get(v, "final_truth")}
        row["field_vs_truth_rel"] = abs(last - row["final_truth"]) / abs(row["final_truth"]) \
            if np.isfinite(row["final_truth"]) and row["final_truth"] != 0 else float("nan")
        row["final_truth_window"], row["final_boundary"], row["final_truth_area"] = win, bnd, area
        row["field_vs_window_truth_rel"] = abs(last - win) / abs(win) if np.isfinite(win) and win else float("nan")
        row["boundary_vs_area_truth_rel"] = abs(bnd - area) / abs(area) if np.isfinite(area) and area \
            else float("nan")
        det_t = float(t[np.searchsorted(idx, df)]) if df >= 0 and df <= idx[-1] else float("nan")
        row["detach_s"], row["detach_truth_s"] = _get(v, "detach_s"), det_t
        row["stall_field_s"], row["stall_truth_s"] = _get(v, "stall_field_s"), _get(v, "stall_truth_s")
        out.append(row)
    return out


def _last(f: h5py.File, key: str) -> float:
    if key not in f:
        return float("nan")
    x = f[key][:]
    x = x[np.isfinite(x)]
    return float(x[-1]) if len(x) else float("nan")


def _runs(summary: dict[str, Any], cond: str) -> list[dict[str, Any]]:
    return [v for v in summary["runs"].values() if v["condition"] == cond]


def _phase_test(summary: dict[str, Any], metric: str, phase: str) -> dict[str, Any] | None:
    return next((t for t in summary["phase_tests"] if t["metric"] == metric and t["phase"] == phase
                 and {t["a"], t["b"]} == {"free", "pinned"}), None)


def findings(summary: dict[str, Any], kurt: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """The four findings with their numbers; ``reproduced`` is the verdict at alpha = 0.05 over runs."""
    fr, pi = _runs(summary, "free"), _runs(summary, "pinned")
    out = []
    for key, what in (("stall_field_s", "longer stall in pinned gels (field strain)"),
                      ("stall_boundary_s", "longer stall in pinned gels (boundary strain)")):
        a = np.array([_get(v, key) for v in fr])
        b = np.array([_get(v, key) for v in pi])
        mw = mann_whitney(a, b)
        ok = np.isfinite(mw.p_value) and np.nanmean(b) > np.nanmean(a) and mw.p_value < 0.05
        out.append({"finding": what, "free": _ms(a), "pinned": _ms(b), "mann_whitney_p": mw.p_value,
                    "n_free": mw.n_a, "n_pinned": mw.n_b, "reproduced": bool(ok)})
    for metric, stat, what in (("cos2theta", "var", "larger variance of C(t) in pinned gels during contraction"),
                               ("q_abs", "mean", "higher q_abs in pinned gels during contraction")):
        t = _phase_test(summary, metric, "contraction")
        per = [f"{metric}_contraction_{stat}"]
        a = np.array([_get(v, per[0]) for v in fr])
        b = np.array([_get(v, per[0]) for v in pi])
        mw = mann_whitney(a, b)
        sign = 1 if t is None or t["a"] == "free" else -1
        row = {"finding": what, "free (per-run)": _ms(a), "pinned (per-run)": _ms(b), "mann_whitney_p_runs": mw.p_value}
        if t is not None:
            row.update(pooled_free=t[f"{stat}_{'a' if sign > 0 else 'b'}"],
                       pooled_pinned=t[f"{stat}_{'b' if sign > 0 else 'a'}"], levene_center=t["levene_center"],
                       levene_p_frames=t["levene_p"], welch_p_frames=t["welch_p_frames_pooled"],
                       bootstrap_p_runs=t["bootstrap_p_runs"])
        ok = np.isfinite(mw.p_value) and np.nanmean(b) > np.nanmean(a) and mw.p_value < 0.05
        row["reproduced"] = bool(ok)
        # the same over the 10-90 % rise window (needs no stall end), per run
        ra = np.array([_get(v, f"{metric}_rise_{stat}") for v in fr])
        rb = np.array([_get(v, f"{metric}_rise_{stat}") for v in pi])
        mr = mann_whitney(ra, rb)
        row.update({"rise window free (per-run)": _ms(ra), "rise window pinned (per-run)": _ms(rb),
                    "rise window mann_whitney_p_runs": mr.p_value,
                    "rise window reproduced": bool(np.isfinite(mr.p_value) and np.nanmean(rb) > np.nanmean(ra)
                                                   and mr.p_value < 0.05)})
        out.append(row)
    for field, kd in kurt.items():
        a = [kd[v["path"]] for v in fr if v["path"] in kd]
        b = [kd[v["path"]] for v in pi if v["path"] in kd]
        ba = np.array([x["bursts"] for x in a], float)
        bb = np.array([x["bursts"] for x in b], float)
        rho_a = np.array([x["spearman_t"] for x in a], float)
        mw = mann_whitney(ba, bb)
        ok = (np.nanmean(bb) > np.nanmean(ba)) and np.isfinite(mw.p_value) and mw.p_value < 0.05 and \
            np.nanmedian(rho_a) < 0
        out.append({"finding": f"kurtosis bursts in pinned gels, low decaying kurtosis in free ({field} field)",
                    "bursts free": _ms(ba), "bursts pinned": _ms(bb), "mann_whitney_p_runs": mw.p_value,
                    "median kappa free": _ms(np.array([x["median"] for x in a], float)),
                    "median kappa pinned": _ms(np.array([x["median"] for x in b], float)),
                    "spearman(kappa, t) free": _ms(rho_a),
                    "rows NaN (low SNR) free/pinned": (int(sum(x["low_snr"] for x in a)),
                                                       int(sum(x["low_snr"] for x in b))),
                    "reproduced": bool(ok)})
    return out


def _ms(x: np.ndarray) -> str:
    x = np.asarray(x, float)
    f = x[np.isfinite(x)]
    if not len(f):
        return "— (n=0)"
    return f"{f.mean():.3g} ± {f.std(ddof=1) if len(f) > 1 else float('nan'):.2g} (n={len(f)})"


def kurtosis_choices(paths: list[str], *, snr_min: float = 2.0, k: int = 3) -> dict[str, dict[str, Any]]:
    """Offline full-row kurtosis per run for the accumulated and the per-step field, same mask and guard."""
    out: dict[str, dict[str, Any]] = {"accumulated": {}, "step": {}}
    for p in paths:
        with h5py.File(p, "r", libver="latest", swmr=True) as f:
            if "maps/hencky_areal_cum_field" not in f or "offline/correlation_mask" not in f:
                continue
            mask = f["offline/correlation_mask"][()].astype(bool)
            t = f["frames/time_s"][:]
            noise = f["metrics/piv_noise_px"][:]
            spacing = float(np.median(np.diff(f["piv/x"][()])))
            step = f["maps/hencky_areal"][:].astype(np.float64)
            step_mask = mask if mask.shape == step.shape[1:] else np.ones(step.shape[1:], bool)
            pre = [float(np.nanstd(step[i][step_mask])) for i in range(len(t)) if t[i] < 0]  # as OnlineAnalysis
            for field, ds in (("accumulated", "maps/hencky_areal_cum_field"), ("step", "maps/hencky_areal")):
                h = CorrelationHistory(history_frames=max(2, len(t)), mask=mask)
                hist: list[float] = []
                pre_sd: list[float] = []
                for i in range(len(t)):
                    if np.isfinite(noise[i]):
                        hist.append(float(noise[i]))
                    if t[i] < 0 and len(pre_sd) < len(pre):
                        pre_sd.append(pre[len(pre_sd)])
                    sd = hencky_step_noise_sd(float(np.median(hist)), spacing, k) if hist else float("nan")
                    if pre_sd:
                        sd = max(sd, float(np.median(pre_sd))) if np.isfinite(sd) else float(np.median(pre_sd))
                    if field == "accumulated":
                        sd *= np.sqrt(i + 1)
                    h.add(f[ds][i].astype(np.float64), noise_sd=sd, snr_min=snr_min)
                ko, _ = h.offline_kurtosis()
                fin = np.isfinite(ko)
                rho = sps.spearmanr(t[fin], ko[fin]).statistic if fin.sum() >= 4 else float("nan")
                out[field][p] = {"bursts": count_bursts(ko), "median": float(np.median(ko[fin])) if fin.any()
                                 else float("nan"), "spearman_t": float(rho), "low_snr": h.n_low_snr,
                                 "rows": len(ko)}
    return out


def main(argv: list[str] | None = None) -> int:
    """Print the checks and the findings; ``--json`` writes them too."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path, help="a gelstream report folder (with summary.json)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    summary = json.loads((a.report / "summary.json").read_text())
    checks = table_checks(summary)
    kurt = kurtosis_choices(list(summary["runs"]))
    found = findings(summary, kurt)
    print("## table against run.h5 and truth")
    for c in checks:
        print(json.dumps(c, default=float))
    print("## findings")
    for f in found:
        print(json.dumps(f, default=float))
    if a.json:
        a.json.write_text(json.dumps({"checks": checks, "findings": found, "kurtosis": kurt}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
