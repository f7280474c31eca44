"""``gelstream report RUN.h5 [RUN.h5 ...] --out DIR``: the paper's figures from runs."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register the ``report`` subcommand."""
    p = sub.add_parser("report", help="figures and a summary from one or more run.h5 files")
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN.h5")
    p.add_argument("--out", type=Path, required=True, help="folder for the PNG figures and summary.json")
    p.add_argument("--overwrite", action="store_true", help="replace figures already in --out")
    p.set_defaults(func=run)


def _fmt(x: float) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.1f} s"


def run(args: argparse.Namespace) -> int:
    """Write the report and print a short summary."""
    from gelstream.tools.report import FIGURES, make_report

    summary = make_report(args.runs, args.out, overwrite=args.overwrite)
    for path, s in summary["runs"].items():
        kinds = ", ".join(f"{e['kind']}@{e['time_s']:.0f}s" for e in s["events"]) or "none"
        print(f"{path}: {s['frames']} frames, stall {_fmt(s['stall_time_s'])}, rise {_fmt(s['rise_time_s'])}, "
              f"events: {kinds}", file=sys.stdout)
    print(f"figures: {', '.join(str(args.out / n) for n in FIGURES)}")
    return 0
