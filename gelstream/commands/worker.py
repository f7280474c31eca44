"""``gelstream worker``: one PIV worker (connects to the source and the aggregator; may run on another host)."""

from __future__ import annotations

import argparse

from gelstream.commands._stage import add_stage_options, guarded, load_any_scene, stage_keys


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``gelstream worker``."""
    p = subparsers.add_parser("worker", help="run one PIV worker (pairs in, fields out)")
    add_stage_options(p, scene_required=False)
    p.add_argument("--worker-id", default=None, help="identity (default: worker-HOST-PID)")
    p.add_argument("--credit", type=int, default=None,
                   help="pairs the worker may hold at once (prefetch; default: the scene's stream.worker_credit, 2)")
    p.add_argument("--threads", type=int, default=None,
                   help="threads of the PIV's parallel kernels (default: every core; a pipeline gives each of its"
                   " local workers cores / workers)")
    p.add_argument("--first-contact-s", type=float, default=None,
                   help="give up when no source answers, s"
                   " (default: the scene's folder-watch timeout_s + 2 peer timeouts + 120 s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run one worker until the source stops."""

    def body() -> int:
        from gelstream.errors import bad_value
        from gelstream.stream.sockets import Endpoints
        from gelstream.stream.stage import StopFlag
        from gelstream.stream.worker import run_worker

        if args.credit is not None and args.credit < 1:
            raise bad_value("--credit", args.credit, "give at least 1")
        if args.threads is not None and args.threads < 1:
            raise bad_value("--threads", args.threads, "give at least 1 (or leave it out: every core)")
        stop = StopFlag(parent_pid=args.parent_pid)
        stop.install()
        scene = load_any_scene(args.scene) if args.scene else None  # its stream settings; PIV comes with the run
        wait_s = args.first_contact_s
        run_worker(scene, Endpoints.parse(args.endpoints), worker_id=args.worker_id, credit=args.credit,
                   stop=stop, first_contact_s=wait_s, keys=stage_keys(args, scene, binder=False),
                   threads=args.threads)
        return 0

    return guarded(args, body)
