"""``gelstream replay PATH --out DIR``: a recorded TIFF (multi-page, ImageJ, OME) or a folder of TIFFs."""

from __future__ import annotations

import argparse
from pathlib import Path

from gelstream.commands._summary import exit_status, print_summary
from gelstream.commands.run import add_pipeline_options, check_pipeline_options, starting


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``gelstream replay``."""
    p = subparsers.add_parser("replay", help="replay a TIFF or a folder of TIFFs through the pipeline")
    p.add_argument("path", type=Path, help="TIFF file or folder of TIFFs")
    add_pipeline_options(p)
    p.add_argument("--scene", type=Path, default=None,
                   help="scene TOML (its source is replaced by PATH); default: a free scene over the whole frame")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=None, help="replay at X times real time")
    pace.add_argument("--max-speed", action="store_true",
                      help="as fast as the workers take frames (the default without --scene)")
    p.add_argument("--interval-s", type=float, default=None,
                   help="frame interval, s, when the file's metadata give none")
    p.add_argument("--channel", type=int, default=None, metavar="C",
                   help="channel (C index) to analyse in a multi-channel file (overrides the scene's)")
    p.add_argument("--uncaging-channel", type=int, default=None, metavar="C2",
                   help="channel whose step up marks the uncaging: t = 0 found from the data unless the scene "
                        "sets uncaging_time_s (overrides the scene's)")
    p.set_defaults(func=run)


def replay_scene(
    path: Path,
    *,
    scene_path: Path | None,
    interval_s: float | None,
    channel: int | None = None,
    uncaging_channel: int | None = None,
):
    """The scene of a replay: the given one with PATH as its source, else a free scene.

    ``channel`` / ``uncaging_channel`` override the scene's ``source.channel`` / ``source.uncaging_channel``;
    the file is probed with the channels the replay will use.
    """
    from gelstream.acquisition.tiff import probe_tiff
    from gelstream.errors import ConfigError, InputError
    from gelstream.stream.scene import load_scene, scene_from_dict

    if scene_path is not None:
        base = load_scene(scene_path).model_dump(mode="json")
    else:
        base = {"name": f"replay-{path.stem}", "description": f"Replay of {path} (free boundary, whole frame)."}
    src = dict(base.get("source", {})) if base.get("source", {}).get("kind") == "tiff" else {}
    src.update(kind="tiff", path=str(Path(path).resolve()))
    if channel is not None:
        src["channel"] = channel
    if uncaging_channel is not None:
        src["uncaging_channel"] = uncaging_channel
    base["source"] = src
    try:
        info = probe_tiff(path, time_axis=src.get("time_axis"), channel=src.get("channel"),
                          z_index=src.get("z_index"), uncaging_channel=src.get("uncaging_channel"))
    except InputError as err:
        if "source.channel" in str(err) and src.get("channel") is None:
            raise ConfigError(f"{err}; on the command line: --channel C (the analysed channel), and "
                              "--uncaging-channel C2 for the uncaging channel") from None
        raise
    if interval_s is not None:
        base["interval_s"] = interval_s
    if info.interval_s is None and base.get("interval_s") is None:
        raise ConfigError(f"{path}: the file gives no frame interval: pass --interval-s SECONDS or --scene FILE.toml")
    return scene_from_dict(base, origin=str(scene_path or path))


def run(args: argparse.Namespace) -> int:
    """Replay the TIFF; print a summary."""
    from gelstream.errors import bad_value
    from gelstream.stream.pipeline import run_pipeline

    check_pipeline_options(args)
    if args.speed is not None and args.speed <= 0:
        raise bad_value("--speed", args.speed, "give a positive multiplier (e.g. 2 for twice real time)")
    if args.interval_s is not None and args.interval_s <= 0:
        raise bad_value("--interval-s", args.interval_s, "give the frame interval in seconds (> 0)")
    scene = replay_scene(args.path, scene_path=args.scene, interval_s=args.interval_s, channel=args.channel,
                         uncaging_channel=args.uncaging_channel)
    pacing = "speed" if args.speed is not None else ("max" if args.max_speed else None)
    label = f"replay {args.path.name}"
    progress = starting(args, label)
    summary = run_pipeline(scene, args.out, overwrite=args.overwrite, n_workers=args.workers,
                           transport=args.transport, pacing=pacing, speed=args.speed, progress=progress,
                           label=label, debug=args.debug, resume=args.resume)
    print_summary(summary, title=f"gelstream replay {args.path}")
    return exit_status(summary)
