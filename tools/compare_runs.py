"""Compare two run.h5 files dataset by dataset: a resumed run against an uninterrupted one.

For every dataset of ``/metrics``, ``/piv``, ``/maps``, ``/truth`` and ``/frames`` present in either
file: equal shapes, and the largest absolute difference (NaN equal to NaN; a NaN on one side only
counts as infinitely different); ``/events`` row by row (kind, frame, emitted_frame, time_s,
confidence, detail). Prints one line per group (the largest difference in it and the dataset that
has it) and, with ``--json``, every dataset's number.

    python -m gelstream.tools.compare_runs A/run.h5 B/run.h5 [--json PATH] [--all]

Exit status 0 when every compared entry agrees within ``--atol`` (default 0: bitwise), else 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from gelstream.stream.sinks.readback import read_h5

GROUPS = ("metrics", "piv", "maps", "truth", "frames", "offline")


def _max_abs_diff(a: Any, b: Any) -> float:
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return float("inf")
    if a.size == 0:
        return 0.0
    if a.dtype.kind not in "fiub" or b.dtype.kind not in "fiub":
        return 0.0 if np.array_equal(a, b) else float("inf")
    a, b = a.astype(np.float64), b.astype(np.float64)
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    if (nan_a != nan_b).any():
        return float("inf")
    ok = ~nan_a
    return float(np.max(np.abs(a[ok] - b[ok]), initial=0.0))


def compare(path_a: str | Path, path_b: str | Path) -> dict[str, Any]:
    """Per group and dataset, the largest absolute difference between two run.h5 files.

    Returns
    -------
    dict
        ``datasets``: ``{"metrics/q_abs": diff, ...}``; ``groups``: ``{"metrics": (diff, name), ...}``;
        ``events``: ``{"rows": (n_a, n_b), "max_time_diff": ..., "max_confidence_diff": ...,
        "mismatched_rows": n}``.
    """
    a, b = read_h5(path_a), read_h5(path_b)
    out: dict[str, Any] = {"datasets": {}, "groups": {}}
    for group in GROUPS:
        ga, gb = a.get(group, {}), b.get(group, {})
        worst, where = 0.0, ""
        for name in sorted(set(ga) | set(gb)):
            if name == "n_images":
                d = 0.0 if ga.get(name) == gb.get(name) else float("inf")
            elif name not in ga or name not in gb:
                d = float("inf")
            else:
                d = _max_abs_diff(ga[name], gb[name])
            out["datasets"][f"{group}/{name}"] = d
            if d > worst or not where:
                worst, where = max(worst, d), f"{group}/{name}"
        out["groups"][group] = (worst, where if ga or gb else "")
    ea, eb = a["events"], b["events"]
    mismatched = abs(len(ea) - len(eb))
    t_diff = c_diff = 0.0
    for ra, rb in zip(ea, eb, strict=False):
        if (ra["kind"], ra["frame"], ra["emitted_frame"], ra["detail"]) != (rb["kind"], rb["frame"],
                                                                            rb["emitted_frame"], rb["detail"]):
            mismatched += 1
        t_diff = max(t_diff, _max_abs_diff(ra["time_s"], rb["time_s"]))
        c_diff = max(c_diff, _max_abs_diff(ra["confidence"], rb["confidence"]))
    out["events"] = {"rows": (len(ea), len(eb)), "max_time_diff": t_diff, "max_confidence_diff": c_diff,
                     "mismatched_rows": mismatched}
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line: print the comparison table; exit 1 when something differs beyond ``--atol``."""
    p = argparse.ArgumentParser(prog="compare_runs", description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    p.add_argument("--atol", type=float, default=0.0, help="largest difference still called equal")
    p.add_argument("--json", type=Path, default=None, help="write every dataset's difference here")
    p.add_argument("--all", action="store_true", help="print every dataset, not only each group's largest")
    args = p.parse_args(argv)
    res = compare(args.a, args.b)
    print(f"{'group':<8} {'datasets':>8} {'max |a-b|':>12}  where")
    for group, (worst, where) in res["groups"].items():
        n = sum(1 for k in res["datasets"] if k.startswith(group + "/"))
        print(f"{group:<8} {n:>8} {worst:>12.3g}  {where}")
    e = res["events"]
    worst_e = max(e["max_time_diff"], e["max_confidence_diff"])
    print(f"{'events':<8} {e['rows'][0]:>4}/{e['rows'][1]:<3} {worst_e:>12.3g}  mismatched: {e['mismatched_rows']}")
    if args.all:
        for name, d in res["datasets"].items():
            print(f"  {name:<40} {d:.3g}")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1, default=str))
    worst = max([d for d in res["datasets"].values()] + [e["max_time_diff"], e["max_confidence_diff"]])
    return 0 if worst <= args.atol and e["mismatched_rows"] == 0 else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
