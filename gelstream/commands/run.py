"""``gelstream run SCENE --out DIR``: any scene, a TOML file or a built-in scene's name, end to end.

The stages run as separate processes; ``gelstream scenes`` lists the built-in scenes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from gelstream.commands._summary import exit_status, print_summary


def add_pipeline_options(p: argparse.ArgumentParser) -> None:
    """``--out``, ``--overwrite``, ``--workers``, ``--transport``, ``--no-progress``."""
    p.add_argument("--out", required=True, type=Path, help="output folder (run.h5, run.rrd, run.log)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs in --out")
    p.add_argument("--resume", action="store_true",
                   help="continue the run recorded in --out (after its aggregator or source died): same scene")
    p.add_argument("--workers", type=int, default=None, help="PIV worker processes, 1 to 64 (default: the scene's)")
    p.add_argument("--transport", choices=["ipc", "tcp"], default=None, help="default: the scene's")
    p.add_argument("--no-progress", action="store_true", help="no progress output on stderr")


def check_pipeline_options(args: argparse.Namespace) -> None:
    """Refuse option values no run can use, before anything starts or is created.

    Raises
    ------
    ConfigError
        ``--workers`` outside 1..64.
    """
    from gelstream.errors import bad_value

    if args.workers is not None and not 1 <= args.workers <= 64:
        raise bad_value("--workers", args.workers, "give 1 to 64 worker processes")
    if getattr(args, "resume", False) and args.overwrite:
        raise bad_value("--resume", True, "--resume continues the recorded run, --overwrite replaces it: give one")


def starting(args: argparse.Namespace, label: str) -> bool:
    """Say at once that the stages are starting (their start-up takes seconds); True when progress is shown.

    The line goes to stdout, so that an error stays the one line on stderr.
    """
    from gelstream.stream.pipeline import check_outputs

    if args.no_progress:
        return False
    if not getattr(args, "resume", False):
        check_outputs(args.out, overwrite=args.overwrite)  # an existing output is refused before the line
    print(f"{label}: starting stages…", flush=True)
    return True


def resolve_scene(scene: Path) -> Path:
    """A scene file, or the built-in scene of that name (``gelstream run demo``).

    Raises
    ------
    ConfigError
        Neither a file nor a built-in scene (the message lists the built-in ones).
    """
    from gelstream.errors import ConfigError
    from gelstream.stream.scene import builtin_scene_path

    path = Path(scene)
    if path.exists() or path.suffix or len(path.parts) > 1:
        if not path.exists():
            raise ConfigError(f"scene file {path} does not exist: give a scene .toml, or a built-in scene's name "
                              f"(gelstream scenes lists them)")  # fmt: skip
        return path
    try:
        return builtin_scene_path(str(path))
    except ConfigError:
        from gelstream.commands.scenes import builtin_names

        raise ConfigError(f"scene {str(path)!r} is neither a file nor a built-in scene: give a scene .toml or one "
                          f"of {builtin_names()} (gelstream scenes)") from None  # fmt: skip


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``gelstream run``."""
    p = subparsers.add_parser("run", help="run any scene: a TOML file or a built-in scene's name")
    p.add_argument("scene", type=Path, metavar="SCENE", help="scene TOML file, or a built-in scene (gelstream scenes)")
    add_pipeline_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the scene; print a summary."""
    from gelstream.stream.pipeline import run_pipeline
    from gelstream.stream.scene import load_scene

    check_pipeline_options(args)
    scene = load_scene(resolve_scene(args.scene))
    progress = starting(args, scene.name)
    summary = run_pipeline(scene, args.out, overwrite=args.overwrite, n_workers=args.workers,
                           transport=args.transport, progress=progress, label=scene.name,
                           debug=args.debug, resume=args.resume)
    print_summary(summary, title=f"gelstream run {args.scene}")
    return exit_status(summary)
