"""The paper's figures from one or more ``run.h5`` files.

Figures (PNG) written to an output folder:

- ``strain.png``: accumulated areal, paper and boundary Hencky strain against
  time since uncaging, the simulated truth where present, events as lines.
- ``activity.png``: the stress-model activity on a log scale, with the fitted
  exponential decay rates before and after a detachment.
- ``order.png``: box plots of ``q_abs`` and ``cos2theta`` per phase and run,
  with Levene (``center='mean'``) and Welch tests against the first run.
- ``intermittency.png``: the strain correlation matrix (offline, full) and the
  kurtosis of its rows, live and offline.
- ``summary.json``: per run, the stall and rise times, decay rates, events and
  final strains; the tests between runs.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from gelstream.analysis.intermittency import correlation_matrix, row_kurtosis
from gelstream.analysis.stats import compare_phases
from gelstream.analysis.stress import decay_rates_around
from gelstream.analysis.timing import PHASES, phase_labels, rise_time, stall_time
from gelstream.errors import InputError, OutputExistsError

PHASE_NAMES = {v: k for k, v in PHASES.items()}
FIGURES = ("strain.png", "activity.png", "order.png", "intermittency.png", "summary.json")


@dataclass
class RunData:
    """What the report needs of one run."""

    label: str
    time_s: np.ndarray
    metrics: dict[str, np.ndarray]
    events: list[dict[str, Any]]
    truth_step: np.ndarray | None
    strain_maps: np.ndarray | None
    summary: dict[str, Any] = field(default_factory=dict)


def load_run(path: str | Path, *, max_maps: int = 400) -> RunData:
    """Read the series, events, truth and (at most ``max_maps``) strain maps of a ``run.h5``.

    Raises
    ------
    InputError
        If the file is missing or not a gelstream run.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"run file {path} does not exist: give the run.h5 of a gelstream run")
    try:
        f = h5py.File(path, "r", libver="latest", swmr=True)
    except OSError as err:
        raise InputError(f"run file {path} is not readable HDF5 ({err})") from None
    with f:
        if "frames/time_s" not in f or "metrics" not in f:
            raise InputError(f"run file {path} has no /frames/time_s or /metrics: is it a gelstream run.h5?")
        t = f["frames/time_s"][:].astype(np.float64)
        metrics = {k: v[: len(t)].astype(np.float64) for k, v in f["metrics"].items()}
        events = []
        if "events" in f:
            for row in f["events"][:]:
                events.append({k: (row[k].decode() if isinstance(row[k], bytes) else row[k].item())
                               for k in row.dtype.names})
        truth = f["truth/mean_areal_hencky"][: len(t)].astype(np.float64) if "truth/mean_areal_hencky" in f else None
        maps = None
        if "maps/hencky_areal" in f:
            ds = f["maps/hencky_areal"]
            step = max(1, int(np.ceil(ds.shape[0] / max_maps)))
            maps = ds[::step].astype(np.float64)
        label = json.loads(f.attrs["scene"]).get("name", path.parent.name) if "scene" in f.attrs else path.stem
    return RunData(label=f"{label} ({path.parent.name})", time_s=t, metrics=metrics, events=events,
                   truth_step=truth, strain_maps=maps)


def _phases(run: RunData) -> np.ndarray:
    if "phase" in run.metrics and np.isfinite(run.metrics["phase"]).any():
        return np.nan_to_num(run.metrics["phase"], nan=-1).astype(int)
    x = run.metrics.get("hencky_areal_cum")
    if x is None:
        return np.full(len(run.time_s), -1)
    st = stall_time(run.time_s, x)
    step = np.diff(np.asarray(x, dtype=np.float64), prepend=np.nan)  # the per-pair step the live phases use
    return phase_labels(step, stall_index=st.index)


def summarise(run: RunData) -> dict[str, Any]:
    """Stall and rise times, decay rates and final values of one run."""
    x = run.metrics.get("hencky_areal_cum", np.full(len(run.time_s), np.nan))
    st = stall_time(run.time_s, x)
    rt = rise_time(run.time_s, x, start_index=max(st.index, 0))
    out: dict[str, Any] = {
        "frames": len(run.time_s),
        "stall_time_s": st.time_s,
        "rise_time_s": rt.rise_time_s,
        "t10_s": rt.t10_s,
        "t90_s": rt.t90_s,
        "final": {k: float(v[-1]) for k, v in run.metrics.items() if len(v)},
        "events": run.events,
    }
    det = [e for e in run.events if e["kind"] == "detachment"]
    if det and "activity" in run.metrics:
        before, after = decay_rates_around(run.time_s, run.metrics["activity"], float(det[0]["time_s"]))
        out["activity_decay"] = {"before": asdict(before), "after": asdict(after)}
    return out


def _event_lines(ax: plt.Axes, run: RunData, color: str) -> None:
    for e in run.events:
        ax.axvline(e["time_s"], color=color, lw=0.8, ls=":", alpha=0.8)
        ax.annotate(e["kind"], (e["time_s"], 1.0), xycoords=("data", "axes fraction"), rotation=90,
                    va="top", ha="right", fontsize=7, color=color)


def plot_strain(runs: list[RunData], path: Path) -> None:
    """Accumulated strains against time, with truth and events."""
    fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
    for i, run in enumerate(runs):
        c = f"C{i}"
        for name, ls in (("hencky_areal_cum", "-"), ("hencky_paper_cum", "--"), ("boundary_hencky_cum", "-.")):
            if name in run.metrics:
                ax.plot(run.time_s, run.metrics[name], ls, color=c, label=f"{name} — {run.label}")
        if run.truth_step is not None:
            ax.plot(run.time_s, np.nancumsum(run.truth_step), ":", color="k", lw=1.5, label=f"truth — {run.label}")
        _event_lines(ax, run, c)
    ax.set_xlabel("time since uncaging (s)")
    ax.set_ylabel("accumulated Hencky strain (contraction < 0)")
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_activity(runs: list[RunData], path: Path) -> None:
    """Activity <sigma^2> on a log scale."""
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    for i, run in enumerate(runs):
        a = run.metrics.get("activity")
        if a is None:
            continue
        pos = np.where(a > 0, a, np.nan)
        if np.isfinite(pos).any():
            ax.semilogy(run.time_s, pos, color=f"C{i}", label=run.label)
        _event_lines(ax, run, f"C{i}")
    ax.set_xlabel("time since uncaging (s)")
    ax.set_ylabel("activity ⟨σ²⟩ (model units)")
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_order(runs: list[RunData], path: Path) -> dict[str, Any]:
    """Box plots of q_abs and cos2theta per phase; tests of each run against the first."""
    tests: dict[str, Any] = {}
    fig, axes = plt.subplots(1, 2, figsize=(9, 4), constrained_layout=True)
    phases = [_phases(r) for r in runs]
    for ax, name in zip(axes, ("q_abs", "cos2theta"), strict=True):
        data, labels = [], []
        for run, ph in zip(runs, phases, strict=True):
            x = run.metrics.get(name, np.full(len(run.time_s), np.nan))
            for code, pname in PHASE_NAMES.items():
                sel = x[(ph == code) & np.isfinite(x)]
                data.append(sel if len(sel) else np.array([np.nan]))
                labels.append(f"{pname}\n{run.label[:14]}")
        ax.boxplot(data, tick_labels=labels)
        ax.tick_params(axis="x", labelsize=6)
        ax.set_title(name)
        for j in range(1, len(runs)):
            res = compare_phases(runs[0].metrics.get(name, []), phases[0], runs[j].metrics.get(name, []), phases[j])
            tests[f"{name}: {runs[0].label} vs {runs[j].label}"] = {
                PHASE_NAMES[p]: {"levene_center": lv.center, "levene_p": lv.p_value, "welch_p": wt.p_value}
                for p, (lv, wt) in res.items()
            }
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return tests


def plot_intermittency(runs: list[RunData], path: Path) -> None:
    """Offline correlation matrix of the first run with strain maps, and kurtosis series."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    shown = False
    for run in runs:
        if run.strain_maps is not None and len(run.strain_maps) >= 2 and not shown:
            c = correlation_matrix(list(run.strain_maps))
            im = axes[0].imshow(c, vmin=-1, vmax=1, cmap="RdBu_r", origin="lower")
            fig.colorbar(im, ax=axes[0], label="C_ij")
            axes[0].set_title(f"strain correlation — {run.label}", fontsize=8)
            axes[1].plot(np.linspace(run.time_s[0], run.time_s[-1], len(c)), row_kurtosis(c), "k.",
                         label="offline (full rows)")
            shown = True
        if "kurtosis" in run.metrics:
            axes[1].plot(run.time_s, run.metrics["kurtosis"], label=f"live — {run.label}")
    if not shown:
        axes[0].text(0.5, 0.5, "no strain maps in these runs", ha="center", transform=axes[0].transAxes)
    axes[1].axhline(3.0, color="grey", lw=0.8, ls="--", label="Gaussian (3)")
    axes[1].set_xlabel("time since uncaging (s)")
    axes[1].set_ylabel("kurtosis (Pearson)")
    axes[1].legend(fontsize=7)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def make_report(paths: list[str | Path], out_dir: str | Path, *, overwrite: bool = False) -> dict[str, Any]:
    """Write the figures and ``summary.json`` for the given runs into ``out_dir``.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    out = Path(out_dir)
    existing = [out / n for n in FIGURES if (out / n).exists()]
    if existing and not overwrite:
        raise OutputExistsError(f"{existing[0]} exists: choose another --out or pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)
    runs = [load_run(p) for p in paths]
    with np.errstate(all="ignore"):
        summary: dict[str, Any] = {"runs": {str(p): summarise(r) for p, r in zip(paths, runs, strict=True)}}
        plot_strain(runs, out / "strain.png")
        plot_activity(runs, out / "activity.png")
        summary["tests"] = plot_order(runs, out / "order.png")
        plot_intermittency(runs, out / "intermittency.png")
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary
