"""``gelstream batch PATHS... --out DIR``: re-analyse many recordings (or a simulation sweep) on dask.distributed."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

from gelstream.commands._summary import EXIT_EARLY

DESCRIPTION = """\
Re-analyse many recordings on dask.distributed, one task per recording. Each PATH is a TIFF (multi-page,
ImageJ, OME), a folder of TIFFs (one recording, as `gelstream replay` takes it) or a scene file (.toml, as
`gelstream run` takes it: lattice or synthetic scenes for a sweep). Each task runs the whole pipeline and
writes DIR/<name>/run.h5, run.rrd and run.log, exactly as `replay`/`run` would. By default a local dask
cluster on 127.0.0.1 runs the tasks; --scheduler sends them to a running cluster (the paths must be
readable there). A failed recording is reported and the others go on. Ends with a table and the inputs
of `gelstream report`."""


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``gelstream batch``."""
    p = subparsers.add_parser("batch", help="re-analyse many recordings or a simulation sweep on dask",
                              description=DESCRIPTION)
    p.add_argument("paths", nargs="+", type=Path, metavar="PATH",
                   help="TIFF files, folders of TIFFs, or scene files (.toml)")
    p.add_argument("--out", required=True, type=Path, help="output folder: one subfolder per recording")
    p.add_argument("--scene", type=Path, default=None,
                   help="scene TOML for the TIFF recordings (its source is replaced by each PATH), as in replay")
    p.add_argument("--interval-s", type=float, default=None,
                   help="frame interval, s, for TIFFs whose metadata give none")
    p.add_argument("--channel", type=int, default=None, metavar="C",
                   help="channel to analyse in multi-channel TIFFs, as in replay")
    p.add_argument("--uncaging-channel", type=int, default=None, metavar="C2",
                   help="channel whose step up marks the uncaging in multi-channel TIFFs, as in replay")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running dask scheduler (tcp://HOST:8786); default: a local cluster on 127.0.0.1")
    p.add_argument("--workers", type=int, default=None,
                   help="dask worker processes of the local cluster, each running one recording's pipeline at "
                        "a time (default: half the cores, at least 1)")
    p.add_argument("--piv-workers", type=int, default=None,
                   help="PIV worker processes inside each recording's pipeline (default: the scene's)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs in DIR/<name>/")
    p.add_argument("--resume", action="store_true",
                   help="continue the recordings whose DIR/<name>/run.h5 is incomplete (a batch that died), "
                        "skip the complete ones, run the others")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt


def _status(row: dict[str, Any]) -> str:
    return row["status"] if row["status"] != "failed" else "FAILED"


def summary_table(rows: list[dict[str, Any]]) -> str:
    """One line per recording: name, status, frames, pairs, events, wall time, output or error."""
    w = max([len("recording"), *(len(r["name"]) for r in rows)])
    head = f"{'recording':<{w}}  {'status':<12} {'frames':>6} {'pairs':>6} {'events':>6} {'wall s':>7}  output / error"
    lines = [head, "-" * len(head)]
    for r in rows:
        wall = f"{r['wall_s']:.1f}" if r.get("wall_s") is not None else "-"
        where = r["error"] if r["status"] == "failed" else str(Path(r["out_dir"]) / "run.h5")
        if r.get("resumed"):
            where += " (resumed)" if r["resumed"] == "resumed" else " (complete already: not run again)"
        lines.append(f"{r['name']:<{w}}  {_status(r):<12} {r['frames']:>6} {r['pairs']:>6} {len(r['events']):>6} "
                     f"{wall:>7}  {where}")
    return "\n".join(lines)


def report_inputs(rows: list[dict[str, Any]], out_dir: Path) -> list[str]:
    """The run.h5 files that `gelstream report` can take: every recording that wrote one."""
    return [str(Path(r["out_dir"]) / "run.h5") for r in rows
            if r["status"] != "failed" and (Path(r["out_dir"]) / "run.h5").exists()]


def run(args: argparse.Namespace) -> int:
    """Plan, run on dask, print the table and the report inputs; write DIR/batch-<time>.json."""
    from gelstream.commands._batch import plan_recordings, run_batch
    from gelstream.errors import bad_value

    if args.workers is not None and not 1 <= args.workers <= 256:
        raise bad_value("--workers", args.workers, "give 1 to 256 dask worker processes")
    if args.piv_workers is not None and not 1 <= args.piv_workers <= 64:
        raise bad_value("--piv-workers", args.piv_workers, "give 1 to 64")
    if args.interval_s is not None and args.interval_s <= 0:
        raise bad_value("--interval-s", args.interval_s, "give the frame interval in seconds (> 0)")
    if args.scene is not None and not args.scene.is_file():
        raise bad_value("--scene", str(args.scene), "give the path of an existing scene .toml file")
    if args.resume and args.overwrite:
        raise bad_value("--resume", True, "--resume continues the recorded runs, --overwrite replaces them: give one")
    recordings = plan_recordings(args.paths, args.out, overwrite=args.overwrite, resume=args.resume)
    args.out.mkdir(parents=True, exist_ok=True)
    where = args.scheduler or f"a local cluster ({args.workers or 'default'} workers)"
    print(f"gelstream batch: {len(recordings)} recording(s) on {where}", file=sys.stderr, flush=True)

    def done(row: dict[str, Any]) -> None:
        if row["status"] == "failed":
            print(f"gelstream batch: {row['name']}: failed: {row['error']}", file=sys.stderr, flush=True)

    t0 = time.monotonic()
    old = signal.signal(signal.SIGTERM, _interrupt)  # SIGTERM stops the batch as Ctrl-C does
    try:
        rows = run_batch(recordings, scheduler=args.scheduler, n_workers=args.workers,
                         progress=not args.no_progress, on_done=done,
                         scene_path=str(args.scene.resolve()) if args.scene else None, interval_s=args.interval_s,
                         channel=args.channel, uncaging_channel=args.uncaging_channel, overwrite=args.overwrite,
                         piv_workers=args.piv_workers, resume=args.resume)
    except KeyboardInterrupt:
        print(f"gelstream batch: interrupted after {time.monotonic() - t0:.1f} s: the recordings still running "
              "were stopped (their files are closed, run_stop says why)", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, old)
    wall = time.monotonic() - t0
    index = args.out / f"batch-{time.strftime('%Y%m%dT%H%M%S')}.json"
    index.write_text(json.dumps({"scheduler": args.scheduler, "workers": args.workers, "wall_s": wall,
                                 "recordings": rows}, indent=1))
    n_ok = sum(r["status"] == "completed" for r in rows)
    print(summary_table(rows))
    print(f"{n_ok} of {len(rows)} recording(s) completed in {wall:.1f} s; index {index}")
    inputs = report_inputs(rows, args.out)
    if inputs:
        print("report inputs:")
        print("  gelstream report " + " ".join(inputs) + f" --out {args.out / 'report'}")
    return 0 if n_ok == len(rows) else EXIT_EARLY
