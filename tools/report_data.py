"""What `gelstream report` reads of each run and the per-run numbers it derives.

`find_runs` turns ``RUN.h5`` / ``RUNDIR`` arguments into files, `load_run`
reads one (refusing another schema version with what to do), `conditions`
groups the runs (by boundary, by scene name, or by a CSV), and `per_run`
computes the per-run values the statistics compare: stall times on the field
and the boundary strain (`analysis.timing`), rise time, final strains, the
exponential rise time constant, activity decay rates, the front speed, the
kurtosis and the stress-model fit where the run has ℰ_sim.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from gelstream.analysis import timing
from gelstream.analysis.fits import exponential_rise, front_speed, strain_kymograph
from gelstream.analysis.intermittency import correlation_matrix, row_kurtosis
from gelstream.analysis.stress import decay_rates_around, fit_stress_model
from gelstream.errors import InputError

SCHEMA_VERSION = 4
"""The run.h5 schema this report reads (`stream.sinks.hdf5_sink.HDF5_SCHEMA_VERSION`); 2 and 3 too (3 only adds
per-pair /piv flags, 4 only the event kind ``partial_slip``)."""
PHASE_NAMES = {v: k for k, v in timing.PHASES.items()}
ORDER_METRICS = ("cos2theta", "q_abs", "nematic_order")
MAX_MAPS = 400
MAX_IMAGES = 24


@dataclass
class RunData:
    """One run as the report uses it (arrays over the T analysed pairs)."""

    path: Path
    name: str
    boundary: str
    run_id: str
    time_s: np.ndarray
    index: np.ndarray
    interval_s: float
    pixel_size_um: float
    metrics: dict[str, np.ndarray]
    events: list[dict[str, Any]]
    truth: dict[str, np.ndarray]
    truth_attrs: dict[str, Any]
    summary: dict[str, Any]
    offline: dict[str, np.ndarray]
    cum_maps: np.ndarray | None
    map_time_s: np.ndarray | None
    grid_x: np.ndarray | None
    images: np.ndarray | None
    image_time_s: np.ndarray | None
    walls_px: tuple[float, float] | None
    condition: str = ""
    values: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """Short label: the run's folder (runs of one scene share a name)."""
        return self.path.parent.name or self.name


def find_runs(args: list[str | Path]) -> list[Path]:
    """``RUN.h5`` files from arguments that are files, run folders or folders of run folders (sorted).

    Raises
    ------
    InputError
        For an argument that is neither, naming it.
    """
    out: list[Path] = []
    for a in args:
        p = Path(a)
        if p.is_file():
            out.append(p)
        elif p.is_dir() and (p / "run.h5").is_file():
            out.append(p / "run.h5")
        elif p.is_dir() and sorted(p.glob("*/run.h5")):
            out.extend(sorted(p.glob("*/run.h5")))
        else:
            raise InputError(f"{p} is not a run.h5, a run folder (with run.h5) or a folder of run folders: "
                             "give the run.h5 files or their folders")
    seen: dict[Path, None] = {}
    for p in out:
        seen.setdefault(p.resolve(), None)
    return [Path(p) for p in seen]


def _open(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r", libver="latest", swmr=True)
    except OSError as err:
        raise InputError(f"run file {path} is not readable HDF5 ({err}): give the run.h5 of a gelstream run") from None


def load_run(path: str | Path) -> RunData:
    """Read a ``run.h5`` of schema version `SCHEMA_VERSION`.

    Raises
    ------
    InputError
        If the file is missing, not a gelstream run, or of another schema version (the message says what to do).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"run file {path} does not exist: give the run.h5 of a gelstream run")
    with _open(path) as f:
        if "frames/time_s" not in f or "metrics" not in f:
            raise InputError(f"run file {path} has no /frames/time_s or /metrics: is it a gelstream run.h5?")
        version = f.attrs.get("schema_version")
        version = int(version) if version is not None else None
        if version not in (2, 3, SCHEMA_VERSION):
            raise InputError(
                f"run file {path} has schema_version {version}; this report reads version {SCHEMA_VERSION} "
                f"(cos2theta and q_abs changed meaning in 2): re-analyse the recorded frames with this gelstream "
                f"(gelstream replay on the TIFF, or gelstream run on the scene), or report it with the gelstream "
                f"release that wrote it")
        t = f["frames/time_s"][:].astype(np.float64)
        n = len(t)
        index = f["frames/index"][:n].astype(np.int64) if "frames/index" in f else np.arange(1, n + 1)
        metrics = {k: v[:n].astype(np.float64) for k, v in f["metrics"].items()}
        events = []
        for row in f["events"][:] if "events" in f else []:
            events.append({k: (row[k].decode() if isinstance(row[k], bytes) else row[k].item())
                           for k in row.dtype.names})
        truth = ({k: v[:n] for k, v in f["truth"].items() if v.ndim == 1} if "truth" in f else {})
        truth_attrs = dict(f["truth"].attrs) if "truth" in f else {}
        offline = {k: v[()] for k, v in f["offline"].items()} if "offline" in f else {}
        scene = json.loads(f.attrs["scene"]) if "scene" in f.attrs else {}
        stop = json.loads(f.attrs["run_stop"]) if "run_stop" in f.attrs else {}
        cum_maps = map_t = None
        if "maps/hencky_areal_cum_field" in f:
            ds = f["maps/hencky_areal_cum_field"]
            step = max(1, int(np.ceil(ds.shape[0] / MAX_MAPS)))
            cum_maps = ds[::step].astype(np.float64)
            map_t = t[::step][: len(cum_maps)]
        images = img_t = None
        if "frames/image" in f and f["frames/image"].shape[0]:
            ds = f["frames/image"]
            idx = np.unique(np.linspace(0, ds.shape[0] - 1, min(MAX_IMAGES, ds.shape[0])).astype(int))
            images = np.stack([ds[i] for i in idx]).astype(np.float32)
            img_t = f["frames/image_time_s"][:][idx] if "frames/image_time_s" in f else None
        gx = f["piv/x"][()] if "piv/x" in f else None
    b = scene.get("boundary", {})
    walls = (float(b["left_wall_px"]), float(b["right_wall_px"])) if b.get("kind") == "pinned" and \
        b.get("left_wall_px") is not None else None
    return RunData(
        path=path, name=str(scene.get("name", path.parent.name)), boundary=str(b.get("kind", "unknown")),
        run_id=str(stop.get("run_id", "")), time_s=t, index=index, interval_s=float(scene.get("interval_s", np.nan)),
        pixel_size_um=float(scene.get("pixel_size_um", 1.0)), metrics=metrics, events=events, truth=truth,
        truth_attrs=truth_attrs, summary=dict(stop.get("analysis_summary") or {}), offline=offline,
        cum_maps=cum_maps, map_time_s=map_t, grid_x=gx, images=images, image_time_s=img_t, walls_px=walls,
    )


def conditions(runs: list[RunData], group_by: str) -> dict[str, list[RunData]]:
    """Group runs by ``'boundary'`` (default), ``'name'`` (scene name) or a CSV file.

    The CSV has a header with ``run`` (a run.h5 path, its folder, its folder's name or its run_id)
    and ``condition``. Every run must be named in it.

    Raises
    ------
    InputError
        For a CSV that lacks the columns or a run it does not name.
    """
    if group_by == "boundary":
        keys = {id(r): r.boundary for r in runs}
    elif group_by == "name":
        keys = {id(r): r.name for r in runs}
    else:
        p = Path(group_by)
        if not p.is_file():
            raise InputError(f"--group-by {group_by}: not 'boundary', 'name' or an existing CSV file "
                             "(columns run, condition)")
        with p.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        if not rows or not {"run", "condition"} <= set(rows[0]):
            raise InputError(f"--group-by {p}: the CSV needs a header with the columns 'run' and 'condition'")
        table = {r["run"].strip(): r["condition"].strip() for r in rows}
        keys = {}
        for r in runs:
            names = (str(r.path), str(r.path.parent), r.path.parent.name, r.run_id, str(r.path.resolve()),
                     str(r.path.parent.resolve()))
            hit = next((table[n] for n in names if n in table), None)
            if hit is None:
                raise InputError(f"--group-by {p}: run {r.path} is not in the CSV: add a row 'run,condition' "
                                 f"with its path, folder name ({r.path.parent.name}) or run_id")
            keys[id(r)] = hit
    out: dict[str, list[RunData]] = {}
    for r in runs:
        r.condition = keys[id(r)]
        out.setdefault(r.condition, []).append(r)
    return out


def phases(run: RunData) -> np.ndarray:
    """Phase code per pair: the stored ``/metrics/phase`` (one definition live and offline) where it was
    computed, else `timing.phase_labels` on the accumulated field strain."""
    ph = run.metrics.get("phase")
    if ph is not None and np.isfinite(ph).any():
        return np.nan_to_num(ph, nan=-1).astype(int)
    step, bad = _field_step(run.metrics, len(run.time_s))
    st = timing.stall_time(run.time_s, step, bad=bad)
    return np.asarray(timing.phase_labels(step, stall_index=st.index, bad=bad), int)


def _field_step(m: dict[str, np.ndarray], n: int) -> tuple[np.ndarray, np.ndarray]:
    """The per-pair field step strain (the live stall and phase signal) and the bad-pair flags."""
    step = m.get("hencky_areal")
    if step is None or not np.isfinite(step).any():
        step = np.diff(m.get("hencky_areal_cum", np.full(n, np.nan)), prepend=np.nan)
    bad = np.nan_to_num(m.get("bad_pair", np.zeros(n)), nan=0.0) > 0
    return np.asarray(step, np.float64), bad


def _stall(t: np.ndarray, x: np.ndarray, bad: np.ndarray | None = None) -> timing.StallResult:
    return timing.stall_time(t, x, bad=bad)


def _live_stall(t: np.ndarray, summary: dict[str, Any], key: str, code_key: str) -> tuple[float, int, str] | None:
    """The stall the live analysis found (run_stop's ``analysis_summary``): (time, index into ``t``, reason).

    The live field stall is tested on the median step over the gel interior, which run.h5 does not keep
    (``/metrics/hencky_areal`` is the mean): the report takes the live value where the run has one, so that
    it and the live event agree. None when the run has no summary (a run that was killed).
    """
    if key not in summary or code_key not in summary:
        return None
    ts, code = summary[key], summary[code_key]
    ts = float("nan") if ts is None else float(ts)
    reasons = {float(v): k for k, v in timing.STALL_REASON_CODES.items()}
    reason = reasons.get(float("nan") if code is None else float(code), "")
    if not np.isfinite(ts):
        return float("nan"), -1, reason or timing.NEVER_LEFT
    at = np.flatnonzero(np.isclose(t, ts, rtol=0, atol=1e-6))
    return ts, int(at[0]) if at.size else int(np.searchsorted(t, ts)), ""


def _last_finite(x: np.ndarray | None) -> float:
    if x is None:
        return float("nan")
    f = np.asarray(x, np.float64)
    f = f[np.isfinite(f)]
    return float(f[-1]) if len(f) else float("nan")


def correlation(run: RunData) -> tuple[np.ndarray, np.ndarray] | None:
    """The offline correlation matrix and the times of its rows (from ``/offline``, else from the maps)."""
    if "correlation_matrix" in run.offline:
        C = np.asarray(run.offline["correlation_matrix"], np.float64)
        frames = np.asarray(run.offline.get("correlation_frames", np.arange(len(C))))
        idx = run.index
        t = np.interp(frames, idx, run.time_s) if len(idx) >= 2 else run.time_s[-len(C):]
        return C, np.asarray(t, np.float64)
    if run.cum_maps is not None and len(run.cum_maps) >= 2:
        return correlation_matrix(list(run.cum_maps)), run.map_time_s
    return None


def per_run(run: RunData) -> dict[str, Any]:
    """The per-run values (independent units for the statistics between conditions)."""
    t, m = run.time_s, run.metrics
    nan = float("nan")
    field_x = m.get("hencky_areal_cum", np.full(len(t), nan))
    bnd_x = m.get("boundary_hencky_cum")
    step, bad = _field_step(m, len(t))
    # the field strain on its per-pair step, the boundary strain on its level; the live values where present
    st_f = _stall(t, step, bad)
    f_time, f_index, f_reason = st_f.time_s, st_f.index, getattr(st_f, "reason", "") or (
        "" if st_f.index >= 0 else timing.NEVER_LEFT)
    live = _live_stall(t, run.summary, "stall_time_s", "stall_reason_code")
    if live is not None:
        f_time, f_index, f_reason = live
    st_b = _stall(t, bnd_x, bad) if bnd_x is not None and np.isfinite(bnd_x).any() else None
    b_time = st_b.time_s if st_b is not None else nan
    live_b = _live_stall(t, run.summary, "stall_time_boundary_s", "stall_boundary_reason_code")
    if live_b is not None:
        b_time = live_b[0]
    rt = timing.rise_time(t, field_x, start_index=max(f_index, 0))
    v: dict[str, Any] = {
        "run": run.label, "condition": run.condition, "boundary": run.boundary, "name": run.name,
        "path": str(run.path), "pairs": len(t),
        "stall_field_s": f_time, "stall_boundary_s": b_time,
        "stall_reason": f_reason,
        "rise_s": rt.rise_time_s, "t10_s": rt.t10_s, "t90_s": rt.t90_s,
        "final_field": _last_finite(field_x), "final_boundary": _last_finite(bnd_x),
        "final_paper": _last_finite(m.get("hencky_paper_cum")),
        "final_linear_contractility_sum": float(np.nansum(m["linear_contractility"]))
        if "linear_contractility" in m else nan,
    }
    if "mean_areal_hencky" in run.truth:
        tr = np.asarray(run.truth["mean_areal_hencky"], np.float64)
        v["final_truth"] = float(np.nansum(tr))
        st_t = _stall(t, tr)
        v["stall_truth_s"] = st_t.time_s
    if "hencky_window_cum_mean" in run.truth:
        v["final_truth_window"] = _last_finite(np.asarray(run.truth["hencky_window_cum_mean"], np.float64))
    det = [e for e in run.events if e["kind"] == "detachment"]
    v["detach_s"] = float(det[0]["time_s"]) if det else nan
    df = run.truth_attrs.get("detach_frame")
    v["detach_truth_frame"] = int(df) if df is not None and int(df) >= 0 else None
    # exponential rise: free gels from the stall end (t = 0 without one), pinned gels from the detachment
    t0 = v["detach_s"] if np.isfinite(v["detach_s"]) else (f_time if np.isfinite(f_time) else 0.0)
    fit = exponential_rise(t, field_x, t0_s=float(t0))
    span = float(np.nanmax(t) - t0) if len(t) else 0.0
    dt = float(np.nanmedian(np.diff(t))) if len(t) > 1 else 0.0
    if np.isfinite(fit.tau_s) and not fit.tau_s < 5 * span:  # no plateau in sight: tau is not measured
        v["tau_reason"] = f"tau {fit.tau_s:.3g} s > 5x the {span:.3g} s fitted: no plateau within the run"
        fit = type(fit)(float("nan"), float("nan"), fit.amplitude, fit.x0, fit.t0_s, fit.rel_rms, fit.n)
    elif np.isfinite(fit.tau_s) and fit.tau_s < 2 * dt:  # a jump, not a rise: faster than the frames resolve
        v["tau_reason"] = f"tau {fit.tau_s:.3g} s < 2 frame intervals: a jump, not an exponential rise"
        fit = type(fit)(float("nan"), float("nan"), fit.amplitude, fit.x0, fit.t0_s, fit.rel_rms, fit.n)
    v["tau_s"], v["tau_se_s"], v["tau_rel_rms"], v["tau_t0_s"] = fit.tau_s, fit.tau_se_s, fit.rel_rms, fit.t0_s
    run.values["rise_fit"] = fit
    # activity decay around the detachment (or over the run after its peak)
    a = m.get("activity")
    if a is not None and np.isfinite(a).any():
        te = v["detach_s"] if np.isfinite(v["detach_s"]) else float(t[int(np.nanargmax(a))]) - 1e-9
        before, after = decay_rates_around(t, a, te)
        v["decay_before_per_s"], v["decay_after_per_s"] = before.rate_per_s, after.rate_per_s
        run.values["decay"] = (te, before, after)
    # the order metrics per phase (per-run summaries: independent units)
    ph = phases(run)
    run.values["phases"] = ph
    for name in ORDER_METRICS:
        x = m.get(name)
        for code, pname in PHASE_NAMES.items():
            sel = x[(ph == code) & np.isfinite(x)] if x is not None else np.zeros(0)
            v[f"{name}_{pname}_mean"] = float(sel.mean()) if len(sel) else nan
            v[f"{name}_{pname}_var"] = float(sel.var(ddof=1)) if len(sel) >= 2 else nan
    # the same over the 10-90 % rise of the field strain: a window that needs no stall end (runs without
    # pre-uncaging frames have no phases beyond "lag"), reported beside the phases, never instead of them
    rise_sel = (t >= rt.t10_s) & (t <= rt.t90_s) if np.isfinite(rt.t10_s) and np.isfinite(rt.t90_s) else None
    run.values["rise_sel"] = rise_sel if rise_sel is not None else np.zeros(len(t), bool)
    for name in ORDER_METRICS:
        x = m.get(name)
        sel = x[rise_sel & np.isfinite(x)] if x is not None and rise_sel is not None else np.zeros(0)
        v[f"{name}_rise_mean"] = float(sel.mean()) if len(sel) else nan
        v[f"{name}_rise_var"] = float(sel.var(ddof=1)) if len(sel) >= 2 else nan
    # kurtosis: live causal rows and offline full rows
    k = m.get("kurtosis")
    v["kurtosis_live_max"] = float(np.nanmax(k)) if k is not None and np.isfinite(k).any() else nan
    cor = correlation(run)
    if cor is not None:
        C, ct = cor
        ko = run.offline.get("kurtosis_offline")
        ko = np.asarray(ko, np.float64) if ko is not None else row_kurtosis(C)
        run.values["kurtosis_offline"] = (ct, ko)
        fin = ko[np.isfinite(ko)]
        v["kurtosis_offline_max"] = float(fin.max()) if len(fin) else nan
        v["kurtosis_offline_median"] = float(np.median(fin)) if len(fin) else nan
        v["kurtosis_bursts"] = int(count_bursts(ko))
    v["n_low_snr_rows"] = run.summary.get("n_low_snr_rows", nan)
    # kymograph along the wall-to-wall axis (columns of the reference grid) and its front
    if run.cum_maps is not None and run.grid_x is not None and len(run.cum_maps) >= 2:
        mask = run.offline.get("correlation_mask")
        ky = strain_kymograph(run.cum_maps, None if mask is None else np.asarray(mask, bool))
        rise = v["rise_s"] if np.isfinite(v["rise_s"]) else 0.0
        fr = front_speed(ky, run.map_time_s, run.grid_x, min_span_s=0.5 * rise)
        run.values["kymograph"] = (ky, fr)
        v["front_exists"] = bool(fr.exists)
        v["front_speed_um_per_s"] = fr.speed_px_per_s * run.pixel_size_um if fr.exists else nan
        v["front_reason"] = fr.reason
    # stress model fit (G, eta, zeta, beta) to E_sim where the run has it
    e_sim = run.truth.get("energy")
    if e_sim is not None and all(k in m for k in ("stress_m_ee", "stress_m_ed", "stress_m_dd")):
        try:
            sf = fit_stress_model(t, m["stress_m_ee"], m["stress_m_ed"], m["stress_m_dd"],
                                  np.asarray(e_sim, np.float64))
            v.update(fit_G=sf.G, fit_eta=sf.eta, fit_zeta=sf.zeta, fit_beta_per_s=sf.beta_per_s,
                     fit_rel_rms=sf.rel_rms)
            run.values["stress_fit"] = sf
        except Exception as err:  # a run the fit cannot take is reported, not fatal
            v["fit_reason"] = str(err)
    return v


def count_bursts(k: np.ndarray, *, z: float = 3.0) -> int:
    """Rows whose kurtosis jumps above the running median of the rows before it by ``z`` robust SDs.

    A burst is a row more than ``z`` MADs (scaled to SD) above the median of all earlier finite
    rows, with at least 5 of them; runs of consecutive burst rows count once.
    """
    k = np.asarray(k, np.float64)
    n, prev = 0, False
    for i in range(len(k)):
        hist = k[:i][np.isfinite(k[:i])]
        hit = False
        if len(hist) >= 5 and np.isfinite(k[i]):
            med = np.median(hist)
            mad = 1.4826 * np.median(np.abs(hist - med))
            hit = k[i] > med + z * max(mad, 1e-6 * max(abs(med), 1.0))
        n += hit and not prev
        prev = hit
    return n
