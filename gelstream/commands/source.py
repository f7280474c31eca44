"""``gelstream source``: the source stage alone (binds the work endpoint)."""

from __future__ import annotations

import argparse

from gelstream.commands._stage import add_stage_options, guarded, load_any_scene, stage_keys


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``gelstream source``."""
    p = subparsers.add_parser("source", help="run the source stage alone (frames -> workers)")
    add_stage_options(p)
    p.add_argument("--run-id", default=None, help="run identifier (default: a fresh one)")
    p.add_argument("--pacing", choices=["realtime", "speed", "max"], default=None, help="override the scene's pacing")
    p.add_argument("--speed", type=float, default=None, help="replay speed multiplier (implies --pacing speed)")
    p.add_argument("--worker-wait-s", type=float, default=60.0, help="how long to wait for the first worker, s")
    p.add_argument("--resume-from", type=str, default=None, metavar="PATH",
                   help="continue a run: the run's run.h5 (next to `gelstream aggregator --resume`), or the "
                        "resume point a pipeline wrote")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the source stage until its frames end."""

    def body() -> int:
        from gelstream.acquisition import open_source
        from gelstream.stream.sockets import Endpoints
        from gelstream.stream.source_proc import run_source
        from gelstream.stream.stage import StopFlag, new_run_id

        stop = StopFlag(parent_pid=args.parent_pid)
        stop.install()
        scene = load_any_scene(args.scene)
        endpoints = Endpoints.parse(args.endpoints)
        source = open_source(scene, pacing=args.pacing, speed=args.speed)
        resume = None
        if args.resume_from:
            from gelstream.stream.resume import load_resume_point

            resume = load_resume_point(args.resume_from, block_pairs=getattr(scene.stream, "block_pairs", 1))
        run_source(scene, endpoints, run_id=args.run_id or new_run_id(), source=source, stop=stop,
                   worker_wait_s=args.worker_wait_s, keys=stage_keys(args, scene, binder=True), resume=resume)
        return 0

    return guarded(args, body)
