"""``gelstream report RUN.h5|RUNDIR ... --out DIR [--group-by boundary|name|FILE.csv]``: the paper's analysis."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register the ``report`` subcommand."""
    p = sub.add_parser("report", help="figures, tables and tests between conditions from run.h5 files")
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN.h5|RUNDIR",
                   help="run.h5 files, run folders, or folders of run folders")
    p.add_argument("--out", type=Path, required=True, help="folder for the figures, summary.csv/.md/.json, index.html")
    p.add_argument("--group-by", default="boundary", metavar="boundary|name|FILE.csv",
                   help="conditions: the boundary kind (default), the scene name, or a CSV with columns run,condition")
    p.add_argument("--levene-center", default="median", choices=("median", "mean"),
                   help="Levene's centre: median (Brown-Forsythe, default) or mean (the original, the paper's)")
    p.add_argument("--formats", default=None, metavar="png,pdf,svg",
                   help="figure formats besides PNG (default: $GELSTREAM_FIG_FORMATS or PNG only)")
    p.add_argument("--no-figures", action="store_true", help="tables only (summary.csv/.md/.json, index.html)")
    p.add_argument("--overwrite", action="store_true", help="replace a report already in --out")
    p.set_defaults(func=run)


def _fmt(x: float | None) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.1f} s"


def run(args: argparse.Namespace) -> int:
    """Write the report and print a short summary."""
    import shutil

    from gelstream.tools.report import make_report

    formats = tuple(f for f in args.formats.split(",") if f) if args.formats else None
    created = not args.out.exists()
    try:
        summary = make_report(args.runs, args.out, group_by=args.group_by, overwrite=args.overwrite,
                              levene_center=args.levene_center, formats=formats, figures=not args.no_figures)
    except BaseException:
        if created and args.out.is_dir():
            shutil.rmtree(args.out)  # nothing is left behind by a report that failed
        raise
    for path, s in summary["runs"].items():
        print(f"{path} [{s['condition']}]: {s['pairs']} pairs, stall field {_fmt(s['stall_field_s'])}, "
              f"boundary {_fmt(s['stall_boundary_s'])}, rise {_fmt(s['rise_s'])}", file=sys.stdout)
    for note in summary["notes"]:
        print(f"note: {note}")
    print(f"report: {args.out / 'index.html'} (tables in summary.md, summary.csv)")
    return 0
