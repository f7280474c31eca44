"""The figures of `gelstream report`, one function each, all in `tools.figstyle`'s style.

Every figure has one panel per condition (free, pinned, ...) unless it compares
conditions in one axes; colours are per run, line styles per quantity; events
are marked with `figstyle.event_markers`; noise floors and promised fits are
drawn. Each function returns the paths written (PNG first).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.colors as mcolors
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D

from gelstream.tools import figstyle as fs

from .report_data import ORDER_METRICS, PHASE_NAMES, RunData, correlation

GroupT = dict[str, list[RunData]]


def _panels(groups: GroupT, *, height_in: float = 3.4, width_per: float = 4.6, sharey: bool = True):
    n = max(len(groups), 1)
    fig, axes = fs.figure(n, 1, width_in=max(6.5, width_per * n), height_in=height_in, sharey=sharey)
    return fig, np.atleast_1d(axes)


def _compact_legend(ax, quantities: list[tuple[str, dict]], runs: list[RunData]) -> None:
    """One entry per quantity (its line style, in grey) and one per run (its colour): no N x M legend."""
    h = [Line2D([], [], color="0.3", **st) for _, st in quantities]
    lab = [q for q, _ in quantities]
    h += [Line2D([], [], color=fs.run_color(i), lw=3) for i in range(len(runs))]
    lab += [r.label for r in runs]
    ax.legend(h, lab, loc="upper center", bbox_to_anchor=(0.5, -0.2), borderaxespad=0.0, fontsize=6, ncol=3)


def _mark_events(ax, runs: list[RunData], events_of) -> None:
    """Each run's events as thin lines in its colour; one label per kind (at the median time), none colliding."""
    by_kind: dict[str, list[float]] = {}
    for i, r in enumerate(runs):
        for e in events_of(r):
            by_kind.setdefault(e["kind"], []).append(float(e["time_s"]))
            if len(runs) > 1:
                ax.axvline(float(e["time_s"]), color=fs.run_color(i), lw=0.7, ls=(0, (4, 2)), alpha=0.7, zorder=1)
    if len(runs) == 1:
        fs.event_markers(ax, events_of(runs[0]), color=fs.run_color(0))
        return
    labels = [{"kind": f"{fs.event_name(k)}, median of {len(ts)}", "time_s": float(np.median(ts))}
              for k, ts in by_kind.items()]
    fs.event_markers(ax, labels, color="0.25", min_sep=0.45)  # long labels: one row each unless far apart


def _stall_events(run: RunData) -> list[dict[str, Any]]:
    v = run.values.get("row", {})
    out = []
    for key, kind in (("stall_field_s", "stall, field"), ("stall_boundary_s", "stall, boundary")):
        t = v.get(key, float("nan"))
        if np.isfinite(t):
            out.append({"kind": kind, "time_s": t})
    out += [e for e in run.events if e["kind"] not in ("stall_end",)]
    return out


def strain(groups: GroupT, out: Path, formats) -> list[Path]:
    """Accumulated field and boundary strain against time, stall and detachment marked, truth dotted (a lattice
    run's window-scale truth of the field strain where it has one, else the summed true mean step strain)."""
    fig, axes = _panels(groups, height_in=4.6)
    for ax, (cond, runs) in zip(axes, groups.items(), strict=False):
        for i, r in enumerate(runs):
            for j, name in enumerate(("hencky_areal_cum", "boundary_hencky_cum")):
                if name in r.metrics and np.isfinite(r.metrics[name]).any():
                    ax.plot(r.time_s, r.metrics[name], **fs.series_style(run=i, quantity=j),
                            label=fs.legend_label(name, r.label))
            if "hencky_window_cum_mean" in r.truth:  # lattice: the window-scale truth of the field strain
                ax.plot(r.time_s, r.truth["hencky_window_cum_mean"], **fs.series_style(run=i, quantity=3), lw=1.0)
            elif "mean_areal_hencky" in r.truth:
                ax.plot(r.time_s, np.nancumsum(r.truth["mean_areal_hencky"]), **fs.series_style(run=i, quantity=3),
                        lw=1.0)
        _mark_events(ax, runs, _stall_events)
        ax.set_title(f"{cond} (n = {len(runs)} runs)")
        fs.time_axis(ax)
        ax.set_ylabel("accumulated Hencky strain (1; contraction < 0)")
        _compact_legend(ax, [(fs.label("hencky_areal_cum"), fs.quantity_style(0)),
                             (fs.label("boundary_hencky_cum"), fs.quantity_style(1)),
                             ("truth", {**fs.quantity_style(3), "lw": 1.0})], runs)
    return fs.save(fig, out / "strain", formats=formats)


def activity(groups: GroupT, out: Path, formats) -> list[Path]:
    """Activity on a log scale with the fitted exponential decays before and after the detachment (or peak)."""
    fig, axes = _panels(groups, height_in=4.4)
    for ax, (cond, runs) in zip(axes, groups.items(), strict=False):
        for i, r in enumerate(runs):
            a = r.metrics.get("activity")
            if a is None:
                continue
            pos = np.where(a > 0, a, np.nan)
            ax.semilogy(r.time_s, pos, **fs.series_style(run=i, quantity=0))
            dec = r.values.get("decay")
            if dec is not None:
                te, before, after = dec
                for j, (fit, sel) in enumerate(((before, r.time_s < te), (after, r.time_s >= te)), start=1):
                    if np.isfinite(fit.rate_per_s) and sel.any():
                        tt = r.time_s[sel]
                        ax.semilogy(tt, fit.amplitude * np.exp(-fit.rate_per_s * tt), color=fs.run_color(i),
                                    ls=fs.LINESTYLES[j], lw=1.0)
                rates = ", ".join(f"{w} {f.rate_per_s:.2g}/s" for w, f in (("before", before), ("after", after))
                                  if np.isfinite(f.rate_per_s))
                r.values.setdefault("legend_extra", rates)
        _mark_events(ax, runs, lambda r: [e for e in r.events if e["kind"] == "detachment"])
        ax.set_title(f"{cond} (n = {len(runs)} runs)")
        fs.time_axis(ax)
        ax.set_ylabel(fs.axis_label("activity"))
        _compact_legend(ax, [("activity", fs.quantity_style(0)), ("fitted decay before detachment",
                             fs.quantity_style(1)), ("fitted decay after (from the peak)", fs.quantity_style(2))],
                        runs)
    return fs.save(fig, out / "activity", formats=formats)


def order(groups: GroupT, tests: list[dict[str, Any]], out: Path, formats) -> list[Path]:
    """Box plots of each order metric per phase and condition (frames pooled), with the tests printed."""
    conds = sorted(groups)
    fig, axes = fs.figure(1, 3, width_in=max(7.0, 1.3 * len(conds) * 3), height_in=9.5)
    for ax, name in zip(np.atleast_1d(axes), ORDER_METRICS, strict=True):
        data, labels, colors = [], [], []
        for code, pname in (*PHASE_NAMES.items(), (None, "rise 10-90 %")):
            for ci, cond in enumerate(conds):
                vals = [r.metrics[name][(r.values["rise_sel"] if code is None else r.values["phases"] == code)
                                        & np.isfinite(r.metrics[name])]
                        for r in groups[cond] if name in r.metrics]
                data.append(np.concatenate(vals) if vals else np.zeros(0))
                labels.append(f"{pname} {cond}")
                colors.append(fs.run_color(ci))
        fs.boxplot_n(ax, data, labels, colors=colors, ylabel=fs.axis_label(name))
        if name in ("q_abs", "nematic_order"):
            for ci, cond in enumerate(conds):
                floors = [r.metrics.get("nematic_order_noise_floor") for r in groups[cond]]
                fl = [np.nanmedian(f) for f in floors if f is not None and np.isfinite(f).any()]
                if fl:
                    fs.noise_floor(ax, float(np.median(fl)), label=f"noise floor sqrt(π/4N), {cond} (median)",
                                   color=fs.run_color(ci))
            fs.legend(ax, outside=False, loc="upper left", fontsize=6)
        lines = []
        for t in tests:
            if t["metric"] != name:
                continue
            lines.append(f"{t['phase']}: Levene ({t['levene_center']}) p={t['levene_p']:.2g}, "
                         f"Welch p={t['welch_p_frames_pooled']:.2g} (frames pooled); "
                         f"bootstrap over runs Δ{t['bootstrap_stat']}={t['bootstrap_diff_b_minus_a']:.2g} "
                         f"p={t['bootstrap_p_runs']:.2g} ({t['b']} − {t['a']})")
        ax.set_title(fs.label(name) + (f" — {conds[0]} vs {conds[1]}" if len(conds) == 2 else ""))
        if lines:
            ax.text(0.0, -0.32, "\n".join(lines), transform=ax.transAxes, fontsize=6, va="top", family="monospace")
    return fs.save(fig, out / "order", formats=formats)


def kurtosis(groups: GroupT, out: Path, formats) -> list[Path]:
    """κ(t) of every run: the live causal row (line) and the offline full rows (markers)."""
    fig, axes = _panels(groups, height_in=4.4)
    for ax, (cond, runs) in zip(axes, groups.items(), strict=False):
        for i, r in enumerate(runs):
            k = r.metrics.get("kurtosis")
            if k is not None:
                ax.plot(r.time_s, k, **fs.series_style(run=i, quantity=0), lw=1.0)
            ko = r.values.get("kurtosis_offline")
            if ko is not None:
                ax.plot(ko[0], ko[1], ls="none", marker="o", ms=2.5, color=fs.run_color(i))
        ax.axhline(3.0, color="0.45", lw=0.8, ls=(0, (2, 2)))
        empty = [r for r in runs if not np.isfinite(r.metrics.get("kurtosis", np.full(1, np.nan))).any()]
        if empty:
            lines = [f"{r.label}: no row has a kurtosis ({_low_snr(r)})" for r in empty]
            ax.text(0.02, 0.97, "\n".join(lines), transform=ax.transAxes, va="top", fontsize=6.5, color="0.25")
        tmin = min(float(np.nanmin(r.time_s)) for r in runs)
        tmax = max(float(np.nanmax(r.time_s)) for r in runs)
        if tmax > tmin:
            ax.set_xlim(tmin, tmax)
        ax.set_title(f"{cond} (n = {len(runs)} runs)")
        fs.time_axis(ax)
        ax.set_ylabel(fs.axis_label("kurtosis"))
        _compact_legend(ax, [("live: causal row", fs.quantity_style(0)),
                             ("offline: full row", {"ls": "none", "marker": "o", "ms": 3}),
                             ("Gaussian (3)", {"ls": (0, (2, 2)), "lw": 0.8})], runs)
    return fs.save(fig, out / "kurtosis", formats=formats)


def _low_snr(run: RunData) -> str:
    n = run.summary.get("n_low_snr_rows")
    z = run.summary.get("n_zero_variance_rows")
    parts = []
    if n:
        parts.append(f"{int(n)} of {len(run.time_s)} fields below the SNR guard")
    if z:
        parts.append(f"{int(z)} of zero variance")
    return ", ".join(parts) or "intermittency off or too few frames"


def correlation_maps(groups: GroupT, out: Path, formats) -> list[Path]:
    """C_ij heatmaps, one per run (rows: conditions)."""
    ncol = max(len(r) for r in groups.values())
    fig, axes = fs.figure(ncol, len(groups), width_in=2.3 * ncol + 1, height_in=2.4 * len(groups) + 0.4,
                          squeeze=False)
    im = None
    for row, (cond, runs) in enumerate(groups.items()):
        for col in range(ncol):
            ax = axes[row, col]
            if col >= len(runs):
                ax.axis("off")
                continue
            r = runs[col]
            cor = correlation(r)
            if cor is None:
                ax.text(0.5, 0.5, "no correlation matrix", ha="center", transform=ax.transAxes, fontsize=7)
                continue
            C, t = cor
            ext = (t[0], t[-1], t[0], t[-1]) if len(t) > 1 else None
            cmap = plt.get_cmap("RdBu_r").with_extremes(bad="0.8")
            im = ax.imshow(np.ma.masked_invalid(C), vmin=-1, vmax=1, cmap=cmap, origin="lower", extent=ext,
                           aspect="auto", interpolation="nearest")
            n_nan = int((~np.isfinite(np.diag(C))).sum())
            if n_nan:
                ax.text(0.02, 0.98, f"{n_nan} of {len(C)} rows: no row", transform=ax.transAxes, fontsize=6,
                        va="top", color="0.1", bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 1})
            ax.set_title(f"{cond}: {r.label}", fontsize=7)
            ax.set_xlabel("time j (s)")
            ax.set_ylabel("time i (s)")
    if im is not None:
        fig.colorbar(im, ax=axes, label="correlation C_ij (1); grey: no row (zero variance or below the SNR guard)",
                     shrink=0.8)
    return fs.save(fig, out / "correlation", formats=formats)


def timing(groups: GroupT, values: dict[str, dict[str, Any]], out: Path, formats) -> list[Path]:
    """Stall-time (field, boundary) and rise-time distributions per condition, one point per run."""
    conds = sorted(groups)
    fig, axes = fs.figure(3, 1, width_in=9.0, height_in=3.4)
    for ax, (key, title) in zip(np.atleast_1d(axes), (("stall_field_s", "stall time, field strain"),
                                                      ("stall_boundary_s", "stall time, boundary strain"),
                                                      ("rise_s", "rise time 10-90 %")), strict=True):
        data = [np.array([values[str(r.path)].get(key, np.nan) for r in groups[c]], float) for c in conds]
        fs.boxplot_n(ax, data, conds, colors=[fs.run_color(i) for i in range(len(conds))], ylabel=f"{title} (s)")
        for i, d in enumerate(data):
            fin = d[np.isfinite(d)]
            ax.plot(np.full(len(fin), i + 1) + np.linspace(-0.12, 0.12, len(fin)), fin, "o", ms=3,
                    color=fs.run_color(i), label=None)
        ax.set_title(title + " (one point per run)")
    return fs.save(fig, out / "timing", formats=formats)


def kymograph(groups: GroupT, out: Path, formats) -> list[Path]:
    """Accumulated strain along the wall-to-wall axis against time, the front drawn where one exists."""
    shown = [(c, r) for c, rs in groups.items() for r in rs[:2] if "kymograph" in r.values]
    if not shown:
        return []
    fig, axes = fs.figure(len(shown), 1, width_in=3.2 * len(shown) + 1, height_in=3.4, squeeze=False)
    im = None
    for ax, (cond, r) in zip(axes[0], shown, strict=True):
        ky, fr = r.values["kymograph"]
        x = r.grid_x * r.pixel_size_um
        lim = float(np.nanmax(np.abs(ky))) if np.isfinite(ky).any() else 1.0
        im = ax.pcolormesh(x, r.map_time_s, ky, cmap="PuOr", vmin=-lim, vmax=lim, shading="nearest")
        if r.walls_px is not None:
            for w in r.walls_px:
                ax.axvline(w * r.pixel_size_um, color="0.2", lw=0.8, ls=(0, (4, 2)))
        txt = (f"front {fr.speed_px_per_s * r.pixel_size_um:.3g} µm/s (R² {fr.r2:.2f})" if fr.exists
               else "no front: " + fr.reason)
        ax.set_title(f"{cond}: {r.label}\n" + fs.wrap(txt, 48), fontsize=7)
        ax.set_xlabel("position along the wall-to-wall axis (µm)")
        ax.set_ylabel(fs.TIME_LABEL)
    if im is not None:
        fig.colorbar(im, ax=axes, label=fs.axis_label("hencky_areal_cum") + ", mean over rows", shrink=0.8)
    return fs.save(fig, out / "kymograph", formats=formats)


def free_fit(groups: GroupT, out: Path, formats) -> list[Path]:
    """The exponential rise fit (τ) of the free gels' field strain, data and fitted curves."""
    free = [r for rs in groups.values() for r in rs if r.boundary == "free"]
    if not free:
        return []
    fig, ax = fs.figure(width_in=6.5, height_in=3.8)
    for i, r in enumerate(free):
        ax.plot(r.time_s, r.metrics["hencky_areal_cum"], ls="none", marker=fs.MARKERS[i % 8], ms=2.5,
                color=fs.run_color(i), label=f"measured — {r.label}")
        fit = r.values.get("rise_fit")
        if fit is not None and np.isfinite(fit.tau_s):
            tt = r.time_s[r.time_s >= fit.t0_s]
            ax.plot(tt, fit.curve(tt), color=fs.run_color(i), lw=1.2,
                    label=f"fit τ = {fit.tau_s:.3g} ± {fit.tau_se_s:.2g} s — {r.label}")
    fs.time_axis(ax)
    ax.set_ylabel(fs.axis_label("hencky_areal_cum"))
    ax.set_title("free gels: x0 + A (1 − exp(−(t − t0)/τ)), t0 = stall end (or t = 0)")
    fs.legend(ax)
    return fs.save(fig, out / "free_fit", formats=formats)


def overlay(groups: GroupT, out: Path, formats) -> list[Path]:
    """Time-colour overlay of the frames (the first run of each condition that kept its frames)."""
    shown = [(c, next((r for r in rs if r.images is not None), None)) for c, rs in groups.items()]
    shown = [(c, r) for c, r in shown if r is not None]
    if not shown:
        return []
    fig, axes = fs.figure(len(shown), 1, width_in=3.4 * len(shown) + 1.2, height_in=3.4, squeeze=False)
    cmap = plt.get_cmap("viridis")
    for ax, (cond, r) in zip(axes[0], shown, strict=True):
        imgs = r.images
        lo, hi = np.percentile(imgs, [1, 99.5])
        norm = np.clip((imgs - lo) / max(hi - lo, 1e-9), 0, 1)
        t = r.image_time_s if r.image_time_s is not None else np.arange(len(imgs), dtype=float)
        c = cmap((t - t.min()) / max(np.ptp(t), 1e-9))[:, :3]
        rgb = np.max(norm[..., None] * c[:, None, None, :], axis=0)  # each pixel takes the colour of its brightest time
        h, w = rgb.shape[:2]
        ext = (0, w * r.pixel_size_um, h * r.pixel_size_um, 0)
        ax.imshow(rgb, extent=ext)
        ax.set_title(f"{cond}: {r.label} ({len(imgs)} frames)", fontsize=7)
        ax.set_xlabel("x (µm)")
        ax.set_ylabel("y (µm)")
        ax.grid(False)
        sm = plt.cm.ScalarMappable(cmap=cmap, norm=mcolors.Normalize(t.min(), t.max()))
        fig.colorbar(sm, ax=ax, label=fs.TIME_LABEL, shrink=0.8)
    return fs.save(fig, out / "overlay", formats=formats)


def stress(groups: GroupT, out: Path, formats) -> list[Path]:
    """ℰ_exp (the model activity from the measured strain, fitted parameters) beside ℰ_sim for runs that have it."""
    shown = [r for rs in groups.values() for r in [x for x in rs if "stress_fit" in x.values][:2]]
    if not shown:
        return []
    from gelstream.analysis.stress import activity_from_moments

    fig, axes = fs.figure(len(shown[:4]), 1, width_in=3.6 * len(shown[:4]) + 0.6, height_in=3.6, squeeze=False)
    for ax, r in zip(axes[0], shown[:4], strict=False):
        sf = r.values["stress_fit"]
        m = r.metrics
        e_exp = activity_from_moments(r.time_s, m["stress_m_ee"], m["stress_m_ed"], m["stress_m_dd"], G=sf.G,
                                      eta=sf.eta, zeta=sf.zeta, beta_per_s=sf.beta_per_s)
        ax.semilogy(r.time_s, np.asarray(r.truth["energy"], float), **fs.series_style(run=0, quantity=0),
                    label="ℰ_sim = U_stretch + U_bend (simulation units)")
        ax.semilogy(r.time_s, np.where(e_exp > 0, e_exp, np.nan), **fs.series_style(run=1, quantity=1),
                    label=f"ℰ_exp, fitted: G={sf.G:.3g}, η={sf.eta:.3g} s, ζ={sf.zeta:.3g}, β={sf.beta_per_s:.3g}/s")
        d = r.metrics.get("activity")
        if d is not None:
            ax.semilogy(r.time_s, np.where(d > 0, d, np.nan), **fs.series_style(run=2, quantity=2),
                        label="ℰ_exp, the scene's parameters (the live activity)")
        fs.event_markers(ax, [e for e in r.events if e["kind"] == "detachment"], color="0.3")
        ax.set_title(f"{r.condition}: {r.label} (fit rel. RMS {sf.rel_rms:.2f})", fontsize=7)
        fs.time_axis(ax)
        ax.set_ylabel("energy density (model units; ℰ_sim: simulation units)")
        fs.legend(ax, outside=False, fontsize=5.5)
    return fs.save(fig, out / "stress", formats=formats)
