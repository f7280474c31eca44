"""``gelstream run SCENE.toml --out DIR``: any scene, end to end through separate processes."""

from __future__ import annotations

import argparse
from pathlib import Path

from gelstream.commands._summary import exit_status, print_summary


def add_pipeline_options(p: argparse.ArgumentParser) -> None:
    """``--out``, ``--overwrite``, ``--workers``, ``--transport``."""
    p.add_argument("--out", required=True, type=Path, help="output folder (run.h5, run.rrd, run.log)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs in --out")
    p.add_argument("--workers", type=int, default=None, help="PIV worker processes (default: the scene's)")
    p.add_argument("--transport", choices=["ipc", "tcp"], default=None, help="default: the scene's")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``gelstream run``."""
    p = subparsers.add_parser("run", help="run any scene (source given in the file)")
    p.add_argument("scene", type=Path, help="scene TOML file")
    add_pipeline_options(p)
    p.add_argument("--no-progress", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the scene; print a summary."""
    from gelstream.errors import bad_value
    from gelstream.stream.pipeline import run_pipeline
    from gelstream.stream.scene import load_scene

    if args.workers is not None and not 1 <= args.workers <= 64:
        raise bad_value("--workers", args.workers, "give 1 to 64")
    scene = load_scene(args.scene)
    summary = run_pipeline(scene, args.out, overwrite=args.overwrite, n_workers=args.workers,
                           transport=args.transport, progress=not args.no_progress, label=scene.name,
                           debug=args.debug)
    print_summary(summary, title=f"gelstream run {args.scene}")
    return exit_status(summary)
