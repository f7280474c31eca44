"""``gelstream aggregator``: the aggregator stage alone (binds collect and events, writes the outputs)."""

from __future__ import annotations

import argparse
from contextlib import nullcontext
from pathlib import Path

from gelstream.commands._stage import add_stage_options, guarded, load_any_scene, stage_keys


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``gelstream aggregator``."""
    p = subparsers.add_parser("aggregator", help="run the aggregator stage alone (results -> run.h5, run.rrd)")
    add_stage_options(p, scene_required=False)
    p.add_argument("--out", required=True, type=Path, help="output folder (run.h5, run.rrd)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--resume", action="store_true", help="continue the run whose run.h5 is in --out")
    p.add_argument("--run-id", default=None, help="accept only this run")
    p.add_argument("--summary", type=Path, default=None, help="write the run summary (JSON) here")
    p.add_argument("--first-contact-s", type=float, default=None,
                   help="give up when no run starts, s"
                   " (default: the scene's folder-watch timeout_s + 2 peer timeouts + 120 s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the aggregator until the run ends."""

    def body() -> int:
        from gelstream.stream.aggregator import run_aggregator
        from gelstream.stream.out_folder import OutputLock, prepare_out_dir
        from gelstream.stream.pipeline import check_outputs
        from gelstream.stream.scene import START_UP_S
        from gelstream.stream.sinks.provenance import prefetch
        from gelstream.stream.sockets import Endpoints
        from gelstream.stream.stage import StopFlag

        prefetch()  # run.h5's git_commit, found while the stage starts
        stop = StopFlag(parent_pid=args.parent_pid)
        stop.install()
        scene = load_any_scene(args.scene) if args.scene else None
        if scene is not None and scene.outputs.rerun and scene.outputs.rerun_serve:
            from gelstream.stream.stage_fork import preimport_rerun

            # the largest import, done while the sockets open and the run starts (a live recording is opened
            # before the run; a file-only one in its sink's thread, `stream.sinks.open_sinks`)
            preimport_rerun()
        timeout = scene.stream.peer_timeout_s if scene is not None else None
        keys = stage_keys(args, scene, binder=True)
        wait_s = args.first_contact_s
        if wait_s is None:
            wait_s = scene.first_contact_s() if scene is not None else START_UP_S
        prepare_out_dir(args.out)
        # started by a pipeline (--parent-pid), the supervisor holds the folder; alone, this stage holds it
        with nullcontext() if args.parent_pid is not None else OutputLock(args.out):
            if not args.resume:
                check_outputs(args.out, overwrite=args.overwrite)
            run_aggregator(Endpoints.parse(args.endpoints), out_dir=args.out, overwrite=args.overwrite, stop=stop,
                           peer_timeout_s=timeout, first_contact_s=wait_s,
                           summary_path=args.summary, run_id=args.run_id, keys=keys, resume=args.resume)
        return 0

    return guarded(args, body)
