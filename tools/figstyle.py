"""One figure style for every figure gelstream writes (the report and the benchmarks).

What it guarantees: axis labels with units (from the outputs table,
`gelstream.stream.sinks.outputs_table`), legends in words, a distinct colour
per run and a distinct line style per quantity (colour-blind safe Okabe-Ito
palette), event markers whose labels do not collide, n on every box, noise
floors drawn, PNG plus PDF or SVG on request.

Typical use::

    from gelstream.tools import figstyle as fs

    fs.apply()
    fig, ax = fs.figure()
    for i, run in enumerate(runs):
        for j, name in enumerate(("hencky_areal_cum", "boundary_hencky_cum")):
            ax.plot(t, y, **fs.series_style(run=i, quantity=j), label=fs.legend_label(name, run.label))
        fs.event_markers(ax, run.events, color=fs.run_color(i))
    fs.time_axis(ax)
    ax.set_ylabel(fs.axis_label("hencky_areal_cum"))
    fs.legend(ax)
    fs.save(fig, out / "strain.png", formats=("png", "pdf"))
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from gelstream.stream.sinks.outputs_table import axis_label, label

__all__ = [
    "EVENT_NAMES", "FORMATS", "TIME_LABEL", "apply", "axis_label", "boxplot_n", "event_markers", "event_name",
    "figure", "label", "legend", "legend_label", "noise_floor", "quantity_style", "run_color", "run_style",
    "save", "series_style", "time_axis", "wrap",
]  # fmt: skip

PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000", "#F0E442")
"""Okabe-Ito colours, one per run (yellow last: weak on white)."""
LINESTYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 1)))
"""One line style per quantity drawn in the same axes."""
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
TIME_LABEL = "time since uncaging (s)"
FORMATS = ("png", "pdf", "svg")
"""Formats `save` can write; PNG always, the others on request."""
EVENT_NAMES = {
    "uncaging": "uncaging (t = 0)",
    "stall_end": "stall end",
    "detachment": "detachment",
    "hourglass": "hourglass",
    "local_rupture": "local rupture",
    "global_rupture": "global rupture",
}
RC = {
    "figure.dpi": 100,
    "savefig.dpi": 150,
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 7.5,
    "legend.frameon": False,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.25,
    "lines.linewidth": 1.4,
    "savefig.bbox": "tight",
}


def apply() -> None:
    """Set the project's matplotlib rcParams (call once before plotting)."""
    plt.rcParams.update(RC)


def figure(ncols: int = 1, nrows: int = 1, *, width_in: float = 6.5, height_in: float = 3.8, **kw: Any):
    """``plt.subplots`` with the style applied and constrained layout; returns ``(fig, axes)``."""
    apply()
    return plt.subplots(nrows, ncols, figsize=(width_in, height_in), layout="constrained", **kw)


def run_color(i: int) -> str:
    """Colour of run ``i`` (cycles after 8 runs; the line style then tells them apart)."""
    return PALETTE[i % len(PALETTE)]


def run_style(i: int) -> dict[str, Any]:
    """``color`` and ``marker`` of run ``i``; from the 9th run on the markers differ as well."""
    return {"color": run_color(i), "marker": MARKERS[(i // len(PALETTE) + i) % len(MARKERS)], "markevery": 0.1}


def quantity_style(j: int) -> dict[str, Any]:
    """``linestyle`` of quantity ``j`` drawn in the same axes."""
    return {"linestyle": LINESTYLES[j % len(LINESTYLES)]}


def series_style(*, run: int = 0, quantity: int = 0, markers: bool = False) -> dict[str, Any]:
    """Colour per run, line style per quantity; markers (every 10 % of the points) on request."""
    style = {**quantity_style(quantity), "color": run_color(run)}
    if markers:
        style.update(marker=run_style(run)["marker"], markevery=0.1, markersize=3.5)
    return style


def legend_label(quantity: str | None, run: str | None = None) -> str:
    """Legend text in words: ``"areal Hencky strain, accumulated — pinned gel"``."""
    parts = [label(quantity) if quantity else "", run or ""]
    return " — ".join(p for p in parts if p)


def legend(ax: plt.Axes, *, outside: bool | None = None, **kw: Any):
    """A legend that does not cover the data: outside on the right when there are more than 4 entries."""
    handles, _ = ax.get_legend_handles_labels()
    if not handles:
        return None
    if outside is None:
        outside = len(handles) > 4
    if outside:
        return ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kw)
    return ax.legend(loc=kw.pop("loc", "best"), **kw)


def time_axis(ax: plt.Axes) -> None:
    """Label the x axis as time since uncaging, s."""
    ax.set_xlabel(TIME_LABEL)


def wrap(text: str, width: int = 16) -> str:
    """Wrap a tick label onto lines of at most ``width`` characters (never cut it)."""
    return "\n".join(textwrap.wrap(str(text), width=width, break_long_words=True)) or str(text)


def event_name(kind: str) -> str:
    """An event kind in words (``stall_end`` -> ``stall end``)."""
    return EVENT_NAMES.get(kind, kind.replace("_", " "))


def event_markers(
    ax: plt.Axes,
    events: Iterable[Mapping[str, Any]],
    *,
    color: str = "0.3",
    min_sep: float = 0.09,
    time_key: str = "time_s",
    suffix: str = "",
) -> list[Any]:
    """Vertical lines at events, labels in words stacked so that no two collide.

    Labels go along the top of the axes; a label closer than ``min_sep`` (axes
    fraction) to one already placed moves down a row. Call it after the data
    are drawn (it reads the x limits). Returns the text artists.

    Parameters
    ----------
    events : iterable of mapping
        Each with ``kind`` and ``time_s`` (as `readback.read_h5` gives them).
    color : str
        Colour of lines and labels (use the run's colour for several runs).
    suffix : str
        Appended to each label, e.g. the run's name.
    """
    evs = sorted((float(e[time_key]), str(e["kind"])) for e in events if np.isfinite(float(e[time_key])))
    if not evs:
        return []
    x0, x1 = ax.get_xlim()
    lo, hi = min(x0, min(t for t, _ in evs)), max(x1, max(t for t, _ in evs))
    if hi <= lo:
        hi = lo + 1.0
    ax.set_xlim(lo, hi)
    span = hi - lo
    rows_last: list[float] = []
    out = []
    for t, kind in evs:
        ax.axvline(t, color=color, lw=0.9, ls=(0, (4, 2)), alpha=0.8, zorder=1)
        frac = (t - lo) / span
        row = next((r for r, last in enumerate(rows_last) if frac - last >= min_sep), len(rows_last))
        if row == len(rows_last):
            rows_last.append(frac)
        else:
            rows_last[row] = frac
        text = event_name(kind) + (f" ({suffix})" if suffix else "")
        out.append(ax.annotate(
            text, (t, 1.0), xycoords=("data", "axes fraction"), xytext=(2, -3 - 10 * row),
            textcoords="offset points", ha="left", va="top", fontsize=7, color=color,
            bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8}, zorder=5,
        ))  # fmt: skip
    return out


def noise_floor(
    ax: plt.Axes, value: float | np.ndarray, x: np.ndarray | None = None, *, label: str = "noise floor", **kw: Any
) -> Any:
    """Draw a noise floor: a horizontal line for a scalar, a grey band edge for a series over ``x``."""
    style = {"color": "0.45", "lw": 1.0, "ls": (0, (2, 2)), "label": label, **kw}
    if np.ndim(value) == 0 or x is None:
        return ax.axhline(float(np.nanmean(value)), **style)
    return ax.plot(x, value, **style)[0]


def boxplot_n(
    ax: plt.Axes,
    groups: Sequence[np.ndarray],
    labels: Sequence[str],
    *,
    colors: Sequence[str] | None = None,
    width: int = 14,
    ylabel: str | None = None,
) -> dict[str, Any]:
    """Box plots with ``n = ...`` under every box; an empty group is drawn as "n = 0", never as a blank.

    Parameters
    ----------
    groups : sequence of arrays
        Samples per box (NaN dropped).
    labels : sequence of str
        Tick labels, wrapped at ``width`` characters (never cut).
    colors : sequence of str, optional
        Face colour per box (e.g. the run's colour).
    """
    clean = [np.asarray(g, float)[np.isfinite(np.asarray(g, float))] for g in groups]
    pos = np.arange(1, len(clean) + 1)
    filled = [i for i, g in enumerate(clean) if len(g)]
    art = ax.boxplot([clean[i] for i in filled], positions=pos[filled], widths=0.6, patch_artist=True,
                     medianprops={"color": "k"}, flierprops={"markersize": 2.5}) if filled else {}  # fmt: skip
    for k, i in enumerate(filled):
        box = art["boxes"][k]
        box.set_facecolor((colors[i] if colors else PALETTE[0]) + "55")
        box.set_edgecolor(colors[i] if colors else PALETTE[0])
    ax.set_xticks(pos, [wrap(s, width) for s in labels])
    ax.set_xlim(0.4, len(clean) + 0.6)
    for p, g in zip(pos, clean, strict=True):
        ax.annotate(f"n = {len(g)}", (p, 0.0), xycoords=("data", "axes fraction"), xytext=(0, 3),
                    textcoords="offset points", ha="center", va="bottom", fontsize=7,
                    color="0.2" if len(g) else "0.5")  # fmt: skip
        if not len(g):
            ax.annotate("no samples", (p, 0.5), xycoords=("data", "axes fraction"), ha="center", va="center",
                        fontsize=7, color="0.5", rotation=90)  # fmt: skip
    if ylabel:
        ax.set_ylabel(ylabel)
    return art


def save(fig: plt.Figure, path: str | Path, *, formats: Sequence[str] | None = None, close: bool = True) -> list[Path]:
    """Write ``path`` (its suffix is ignored) as PNG and as every other format asked for.

    Parameters
    ----------
    formats : sequence of str, optional
        Among `FORMATS`; default PNG only, or ``GELSTREAM_FIG_FORMATS`` (e.g. ``png,pdf``).

    Returns
    -------
    list of Path
        The files written, PNG first.

    Raises
    ------
    ValueError
        A format other than png, pdf, svg.
    """
    if formats is None:
        formats = tuple(f for f in os.environ.get("GELSTREAM_FIG_FORMATS", "png").split(",") if f)
    wanted = ["png", *[f.lower().lstrip(".") for f in formats if f.lower().lstrip(".") != "png"]]
    bad = [f for f in wanted if f not in FORMATS]
    if bad:
        raise ValueError(f"figure format {bad[0]!r} is not one of {FORMATS}: choose png, pdf or svg")
    base = Path(path).with_suffix("")
    out = []
    for fmt in dict.fromkeys(wanted):
        p = base.with_suffix(f".{fmt}")
        fig.savefig(p)
        out.append(p)
    if close:
        plt.close(fig)
    return out
