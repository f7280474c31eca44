"""Options and error handling shared by the stage commands (source, worker, aggregator)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from gelstream.errors import GelstreamError


def load_any_scene(path: str | Path) -> Any:
    """A scene from a ``.toml`` file or from the ``.json`` a pipeline writes for its stages."""
    from gelstream.stream.scene import load_scene

    return load_scene(path)


def add_stage_options(p: argparse.ArgumentParser, *, scene_required: bool = True) -> None:
    """``--scene``, ``--endpoints``, ``--parent-pid``, ``--log-prefix``."""
    p.add_argument("--scene", required=scene_required, help="scene file (.toml, or .json written by a pipeline)")
    p.add_argument(
        "--endpoints", required=True,
        help="work=URL,collect=URL,events=URL (ipc://PATH or tcp://HOST:PORT; source binds work, "
        "aggregator binds collect and events)",
    )
    p.add_argument("--parent-pid", type=int, default=None, help="shut down when this process is gone")
    p.add_argument("--log-prefix", default="", help="text in front of every log line (e.g. '[worker-0] ')")
    p.add_argument("--keys", type=Path, default=None,
                   help="CURVE keys folder (`gelstream keys DIR`; default: the scene's stream.keys_dir)")


def stage_keys(args: argparse.Namespace, scene: Any, *, binder: bool) -> Any:
    """The CURVE keys of a stage: ``--keys``, else the scene's ``stream.keys_dir``, else none (plain tcp, warned)."""
    import logging

    from gelstream.stream.curve import load_keys

    folder = args.keys or (scene.stream.keys_dir if scene is not None else None)
    if folder is not None:
        return load_keys(folder, binder=binder)
    if "tcp://" in args.endpoints and not (scene is not None and scene.stream.insecure):
        logging.getLogger("gelstream").warning(
            "tcp without CURVE keys: any process that reaches these ports can talk to this run; "
            "give --keys DIR (gelstream keys DIR) or set stream.insecure = true to say it is intended")
    return None


def guarded(args: argparse.Namespace, body: Callable[[], int]) -> int:
    """Configure logging, run ``body``; a `GelstreamError` becomes one prefixed line and status 2."""
    from gelstream.stream.stage import configure_logging

    configure_logging(prefix=args.log_prefix, debug=args.debug)
    try:
        return body()
    except GelstreamError as err:
        if args.debug:
            raise
        print(f"{args.log_prefix}gelstream: error: {err}", file=sys.stderr, flush=True)
        return 2
