"""Statistics between conditions for `gelstream report`, on independent units.

- Per-run values (stall times, rise time, final strain, tau, ...): one number
  per run; Welch's t-test and Mann-Whitney U between two conditions.
- Per-phase distributions of the order metrics: the paper pools the frames of
  all runs of a condition and tests them (Levene, t-test). We do that too, say
  so ("frames pooled"), print Levene's centre, and add a per-run block
  bootstrap of the same difference (variance for C(t), mean for |Q| and the
  nematic order), whose p-value counts runs, not frames; and the per-run
  variances / means compared as per-run values.
"""

from __future__ import annotations

from itertools import combinations
from typing import Any

import numpy as np

from gelstream.analysis.stats import block_bootstrap, levene, mann_whitney, t_test

from .report_data import ORDER_METRICS, PHASE_NAMES, RunData

PER_RUN_TESTED = ("stall_field_s", "stall_boundary_s", "rise_s", "final_field", "final_boundary", "tau_s",
                  "kurtosis_offline_max", "kurtosis_bursts", "front_speed_um_per_s")
BOOT_STAT = {"cos2theta": "var", "q_abs": "mean", "nematic_order": "mean"}


def _pairs(groups: dict[str, list[RunData]]) -> list[tuple[str, str]]:
    return list(combinations(sorted(groups), 2))


def per_run_tests(groups: dict[str, list[RunData]], values: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Welch and Mann-Whitney between every pair of conditions for each per-run value (the runs are the units)."""
    out = []
    for a, b in _pairs(groups):
        for key in PER_RUN_TESTED + tuple(f"{m}_{p}_{s}" for m in ORDER_METRICS
                                          for p in (*PHASE_NAMES.values(), "rise") for s in ("var", "mean")):
            xa = np.array([_num(values[str(r.path)].get(key)) for r in groups[a]])
            xb = np.array([_num(values[str(r.path)].get(key)) for r in groups[b]])
            if not (np.isfinite(xa).any() or np.isfinite(xb).any()):
                continue
            w, mw = t_test(xa, xb), mann_whitney(xa, xb)
            out.append({"value": key, "a": a, "b": b, "n_a": w.n_a, "n_b": w.n_b,
                        "mean_a": _nanmean(xa), "mean_b": _nanmean(xb), "welch_p": w.p_value,
                        "mann_whitney_p": mw.p_value, "units": "runs"})
    return out


def phase_tests(
    groups: dict[str, list[RunData]], *, center: str = "median", n_boot: int = 2000
) -> list[dict[str, Any]]:
    """Per phase and order metric: Levene (frames pooled, centre printed), Welch (frames pooled), block bootstrap."""
    out = []
    for a, b in _pairs(groups):
        for name in ORDER_METRICS:
            for code, pname in (*PHASE_NAMES.items(), (RISE, "rise 10-90 %")):
                ra = [_phase_values(r, name, code) for r in groups[a]]
                rb = [_phase_values(r, name, code) for r in groups[b]]
                pa, pb = np.concatenate(ra) if ra else np.zeros(0), np.concatenate(rb) if rb else np.zeros(0)
                lv, w = levene(pa, pb, center=center), t_test(pa, pb)
                bs = block_bootstrap(ra, rb, statistic=BOOT_STAT[name], n_boot=n_boot)
                out.append({
                    "metric": name, "phase": pname, "a": a, "b": b, "frames_a": lv.n_a, "frames_b": lv.n_b,
                    "var_a": float(np.var(pa)) if len(pa) else float("nan"),
                    "var_b": float(np.var(pb)) if len(pb) else float("nan"),
                    "mean_a": _nanmean(pa), "mean_b": _nanmean(pb),
                    "levene_center": lv.center, "levene_p": lv.p_value, "welch_p_frames_pooled": w.p_value,
                    "bootstrap_stat": bs.statistic, "bootstrap_diff_b_minus_a": bs.difference,
                    "bootstrap_ci": (bs.ci_low, bs.ci_high), "bootstrap_p_runs": bs.p_value,
                    "runs_a": bs.n_runs_a, "runs_b": bs.n_runs_b,
                })
    return out


RISE = -99
"""Pseudo-phase: the 10-90 % rise of the field strain (exists without a stall end)."""


def _phase_values(run: RunData, name: str, code: int) -> np.ndarray:
    x = run.metrics.get(name)
    sel = run.values.get("rise_sel") if code == RISE else run.values.get("phases")
    if x is None or sel is None:
        return np.zeros(0)
    return x[(sel if code == RISE else sel == code) & np.isfinite(x)]


def _num(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def _nanmean(x: np.ndarray) -> float:
    x = np.asarray(x, np.float64)
    return float(np.nanmean(x)) if np.isfinite(x).any() else float("nan")
