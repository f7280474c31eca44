"""``gelstream report``: the paper's analysis of a day of experiments, from run.h5 files.

    gelstream report RUN.h5|RUNDIR ... --out DIR [--group-by boundary|name|FILE.csv] [--levene-center median|mean]

Runs are grouped into conditions (by boundary kind by default, as the paper
compares free against pinned gels). Written to ``DIR``:

- figures (PNG, plus PDF/SVG with ``--formats``), one panel per condition:
  ``strain`` (field and boundary strain, truth, stall and detachment marked),
  ``activity`` (with the fitted decay rates), ``order`` (box plots of
  ``cos2theta``, ``q_abs`` and ``nematic_order`` per phase and condition, the
  tests printed), ``kurtosis`` (κ(t) of every run, live and offline),
  ``correlation`` (C_ij heatmaps), ``timing`` (stall and rise times per
  condition), ``kymograph`` (strain along the wall-to-wall axis, the front
  speed where a front exists), ``free_fit`` (exponential rise τ of the free
  gels), ``overlay`` (time-colour overlay of the frames, runs that kept them),
  ``stress`` (ℰ_exp with fitted G, η, ζ, β beside ℰ_sim, runs that have ℰ_sim);
- ``summary.csv`` (one row per run), ``summary.md`` (per run, per condition,
  the tests) and ``summary.json`` (everything);
- ``index.html``: one page with the tables and the figures (relative links:
  it opens from the folder, no server).

Statistics are on independent units (`tools.report_stats`): per-run values
with Welch and Mann-Whitney; pooled frames with Levene (centre printed) and a
per-run block bootstrap.
"""

from __future__ import annotations

import csv
import html
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from gelstream.errors import InputError, OutputExistsError

from . import report_figures as figs
from .report_data import RunData, conditions, find_runs, load_run, per_run
from .report_stats import per_run_tests, phase_tests

TABLES = ("summary.csv", "summary.md", "summary.json", "index.html")
FIGURES = ("strain", "activity", "order", "kurtosis", "correlation", "timing", "kymograph", "free_fit", "overlay",
           "stress")
CSV_COLUMNS = (
    "run", "condition", "boundary", "name", "pairs", "stall_field_s", "stall_boundary_s", "stall_truth_s",
    "stall_reason", "rise_s", "t10_s", "t90_s", "final_field", "final_boundary", "final_paper", "final_truth",
    "final_truth_window", "final_linear_contractility_sum", "detach_s", "detach_truth_frame", "tau_s", "tau_se_s",
    "decay_before_per_s", "decay_after_per_s", "cos2theta_contraction_var", "cos2theta_stationary_var",
    "q_abs_contraction_mean", "nematic_order_contraction_mean", "kurtosis_live_max", "kurtosis_offline_max",
    "kurtosis_offline_median", "kurtosis_bursts", "n_low_snr_rows", "front_exists", "front_speed_um_per_s", "fit_G",
    "fit_eta", "fit_zeta", "fit_beta_per_s", "fit_rel_rms", "path",
)


def make_report(
    paths: list[str | Path], out_dir: str | Path, *, group_by: str = "boundary", overwrite: bool = False,
    levene_center: str = "median", formats: tuple[str, ...] | None = None, n_boot: int = 2000,
    figures: bool = True,
) -> dict[str, Any]:
    """Write the report of the given runs into ``out_dir``; return the summary (as in ``summary.json``).

    ``figures=False`` writes the tables only (the statistics are the same).

    Raises
    ------
    InputError
        A path that is no run, a file of another schema version, a bad ``--group-by``.
    OutputExistsError
        ``out_dir`` holds a report and ``overwrite`` is False.
    """
    if levene_center not in ("median", "mean"):
        raise InputError(f"--levene-center {levene_center}: choose 'median' (Brown-Forsythe, default) or 'mean' "
                         "(Levene's original, the paper's)")
    out = Path(out_dir)
    existing = [out / n for n in TABLES if (out / n).exists()] + [p for n in FIGURES for p in out.glob(f"{n}.*")]
    if existing and not overwrite:
        raise OutputExistsError(f"{existing[0]} exists: choose another --out or pass --overwrite")
    files = find_runs(list(paths))
    if not files:
        raise InputError("no run.h5 found in the arguments: give run.h5 files or their folders")
    runs = [load_run(p) for p in files]
    groups = dict(sorted(conditions(runs, group_by).items()))
    out.mkdir(parents=True, exist_ok=True)
    values: dict[str, dict[str, Any]] = {}
    with np.errstate(all="ignore"):
        for r in runs:
            values[str(r.path)] = r.values["row"] = per_run(r)
        run_tests = per_run_tests(groups, values)
        ph_tests = phase_tests(groups, center=levene_center, n_boot=n_boot)
        written: dict[str, list[str]] = {}
        for name, fn in (("strain", lambda: figs.strain(groups, out, formats)),
                         ("activity", lambda: figs.activity(groups, out, formats)),
                         ("order", lambda: figs.order(groups, ph_tests, out, formats)),
                         ("kurtosis", lambda: figs.kurtosis(groups, out, formats)),
                         ("correlation", lambda: figs.correlation_maps(groups, out, formats)),
                         ("timing", lambda: figs.timing(groups, values, out, formats)),
                         ("kymograph", lambda: figs.kymograph(groups, out, formats)),
                         ("free_fit", lambda: figs.free_fit(groups, out, formats)),
                         ("overlay", lambda: figs.overlay(groups, out, formats)),
                         ("stress", lambda: figs.stress(groups, out, formats))):
            written[name] = [p.name for p in fn()] if figures else []
    summary = {
        "group_by": group_by, "levene_center": levene_center,
        "conditions": {c: [str(r.path) for r in rs] for c, rs in groups.items()},
        "runs": values, "per_run_tests": run_tests, "phase_tests": ph_tests,
        "per_condition": per_condition(groups, values), "figures": written,
        "notes": notes(groups, written),
    }
    write_csv(out / "summary.csv", runs)
    (out / "summary.md").write_text(markdown(summary))
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json))
    (out / "index.html").write_text(index_html(summary))
    return summary


def notes(groups: dict[str, list[RunData]], written: dict[str, list[str]]) -> list[str]:
    """What a reader must know: pooled frames, figures left out and why."""
    out = ["Order box plots pool the frames of all runs of a condition (as the paper does): their Levene and "
           "Welch p-values count frames, which are not independent; the block bootstrap resamples whole runs "
           "and its p-value counts runs."]
    if not any(written.values()):
        return [*out, "Figures not drawn (tables only)."]
    why = {"kymograph": "no run has the accumulated strain maps", "free_fit": "no free gel among the runs",
           "overlay": "no run kept its frames (outputs.keep_frames)",
           "stress": "no run has ℰ_sim (/truth/energy, lattice simulation) to fit (G, η, ζ, β) to"}
    for name, reason in why.items():
        if not written.get(name):
            out.append(f"{name}: not drawn: {reason}.")
    if len(groups) < 2:
        out.append("One condition only: no test between conditions.")
    return out


def per_condition(groups: dict[str, list[RunData]], values: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Mean, SD and n (runs) of each per-run number, per condition."""
    out: dict[str, Any] = {}
    for cond, runs in groups.items():
        rows = [values[str(r.path)] for r in runs]
        d: dict[str, Any] = {"runs": len(rows)}
        for key in CSV_COLUMNS:
            xs = np.array([_float(r.get(key)) for r in rows])
            fin = xs[np.isfinite(xs)]
            if len(fin):
                d[key] = {"mean": float(fin.mean()), "sd": float(fin.std(ddof=1)) if len(fin) > 1 else float("nan"),
                          "n": len(fin)}
        out[cond] = d
    return out


def write_csv(path: Path, runs: list[RunData]) -> None:
    """One row per run, the columns of `CSV_COLUMNS`."""
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for r in runs:
            w.writerow([_cell(r.values["row"].get(c)) for c in CSV_COLUMNS])


def _float(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def _cell(x: Any) -> str:
    if x is None:
        return ""
    if isinstance(x, float):
        return "" if math.isnan(x) else f"{x:.6g}"
    return str(x)


def _fmt(x: Any, nd: int = 3) -> str:
    if isinstance(x, bool) or x is None:
        return "—" if x is None else str(x)
    if isinstance(x, (float, np.floating)):
        return "—" if not np.isfinite(x) else f"{x:.{nd}g}"
    return str(x)


MD_RUN_COLUMNS = ("run", "condition", "stall_field_s", "stall_boundary_s", "rise_s", "final_field", "final_boundary",
                  "final_truth", "tau_s", "detach_s", "cos2theta_contraction_var", "q_abs_contraction_mean",
                  "kurtosis_offline_max", "kurtosis_bursts", "front_speed_um_per_s")


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def markdown(summary: dict[str, Any]) -> str:
    """summary.md: per run, per condition, the tests, the notes."""
    runs = list(summary["runs"].values())
    parts = ["# gelstream report", "", f"Conditions by `{summary['group_by']}`: " + ", ".join(
        f"{c} ({len(p)} runs)" for c, p in summary["conditions"].items()), "", "## Per run", "",
        _md_table(list(MD_RUN_COLUMNS), [[_fmt(r.get(c)) for c in MD_RUN_COLUMNS] for r in runs]), "",
        "Times in s since uncaging, strains dimensionless (contraction < 0), front speed in µm/s. "
        "All columns in summary.csv.", "", "## Per condition (mean ± SD over runs, n = runs)", ""]
    keys = ("stall_field_s", "stall_boundary_s", "rise_s", "final_field", "final_boundary", "tau_s",
            "cos2theta_contraction_var", "q_abs_contraction_mean", "kurtosis_offline_max", "kurtosis_bursts")
    rows = []
    for cond, d in summary["per_condition"].items():
        rows.append([cond, str(d["runs"])] + [
            f"{_fmt(d[k]['mean'])} ± {_fmt(d[k]['sd'], 2)} (n={d[k]['n']})" if k in d else "—" for k in keys])
    parts += [_md_table(["condition", "runs", *keys], rows), ""]
    parts += ["## Per-run values between conditions (units: runs)", ""]
    parts += [_md_table(["value", "a", "b", "n_a", "n_b", "mean a", "mean b", "Welch p", "Mann-Whitney p"],
                        [[t["value"], t["a"], t["b"], str(t["n_a"]), str(t["n_b"]), _fmt(t["mean_a"]),
                          _fmt(t["mean_b"]), _fmt(t["welch_p"], 2), _fmt(t["mann_whitney_p"], 2)]
                         for t in summary["per_run_tests"]]), ""]
    parts += [f"## Order metrics per phase (frames pooled; Levene centre = {summary['levene_center']})", ""]
    parts += [_md_table(["metric", "phase", "a", "b", "frames a", "frames b", "var a", "var b", "mean a", "mean b",
                         "Levene p", "Welch p (frames)", "bootstrap Δ (b − a)", "95 % CI", "bootstrap p (runs)"],
                        [[t["metric"], t["phase"], t["a"], t["b"], str(t["frames_a"]), str(t["frames_b"]),
                          _fmt(t["var_a"]), _fmt(t["var_b"]), _fmt(t["mean_a"]), _fmt(t["mean_b"]),
                          _fmt(t["levene_p"], 2), _fmt(t["welch_p_frames_pooled"], 2),
                          f"{t['bootstrap_stat']} {_fmt(t['bootstrap_diff_b_minus_a'])}",
                          f"[{_fmt(t['bootstrap_ci'][0])}, {_fmt(t['bootstrap_ci'][1])}]",
                          _fmt(t["bootstrap_p_runs"], 2)] for t in summary["phase_tests"]]), ""]
    parts += ["## Notes", ""] + [f"- {n}" for n in summary["notes"]] + [""]
    return "\n".join(parts)


def _html_table(md: str) -> str:
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    if len(lines) < 2:
        return ""
    cells = [[html.escape(c.strip()) for c in ln.strip("|").split("|")] for ln in lines]
    head = "".join(f"<th>{c}</th>" for c in cells[0])
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in cells[2:])
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def index_html(summary: dict[str, Any]) -> str:
    """One self-contained page (relative links to the PNGs in the same folder)."""
    md = markdown(summary)
    sections, cur, buf = [], None, []
    for ln in md.splitlines():
        if ln.startswith("## "):
            if cur:
                sections.append((cur, "\n".join(buf)))
            cur, buf = ln[3:], []
        elif cur:
            buf.append(ln)
    if cur:
        sections.append((cur, "\n".join(buf)))
    body = [f"<h1>gelstream report</h1><p>{html.escape(md.splitlines()[2])}</p>"]
    for title, text in sections:
        tab = _html_table(text)
        rest = "".join(f"<p>{html.escape(ln)}</p>" for ln in text.splitlines() if ln and not ln.startswith("|"))
        if title == "Notes":
            rest = "<ul>" + "".join(f"<li>{html.escape(ln[2:])}</li>" for ln in text.splitlines()
                                    if ln.startswith("- ")) + "</ul>"
        body.append(f"<h2>{html.escape(title)}</h2>{tab}{rest}")
    body.append("<h2>Figures</h2>")
    for name, files in summary["figures"].items():
        png = [f for f in files if f.endswith(".png")]
        if png:
            other = " ".join(f'<a href="{html.escape(f)}">{html.escape(f)}</a>' for f in files if f not in png)
            body.append(f'<h3>{html.escape(name)}</h3><p><a href="{png[0]}"><img src="{png[0]}" '
                        f'alt="{html.escape(name)}" style="max-width:100%"></a></p><p>{other}</p>')
    style = ("body{font-family:sans-serif;max-width:1400px;margin:auto;padding:1em}table{border-collapse:collapse;"
             "font-size:12px;margin-bottom:1em}td,th{border:1px solid #ccc;padding:2px 5px;text-align:right}"
             "th{background:#eee}")
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>gelstream report</title><style>{style}</style>"
            f"</head><body>{''.join(body)}</body></html>\n")


def _json(x: Any) -> Any:
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, tuple):
        return list(x)
    return str(x)
