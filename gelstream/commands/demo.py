"""``gelstream demo --out DIR``: the embedded scene (a simulated pinned gel that detaches), end to end."""

from __future__ import annotations

import argparse

from gelstream.commands._summary import exit_status, print_summary
from gelstream.commands.run import add_pipeline_options, check_pipeline_options, starting


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``gelstream demo``."""
    p = subparsers.add_parser("demo", help="run the embedded demo scene (simulated pinned gel that detaches)")
    add_pipeline_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the demo scene; print a summary."""
    from gelstream.stream.pipeline import run_pipeline
    from gelstream.stream.scene import builtin_scene_path, load_scene

    check_pipeline_options(args)
    scene = load_scene(builtin_scene_path("demo"))
    progress = starting(args, "demo")
    summary = run_pipeline(scene, args.out, overwrite=args.overwrite, n_workers=args.workers,
                           transport=args.transport, progress=progress, label="demo", debug=args.debug,
                           resume=args.resume)
    print_summary(summary, title="gelstream demo")
    return exit_status(summary)
