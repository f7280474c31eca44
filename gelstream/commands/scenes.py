"""``gelstream scenes``: list the built-in scenes (``gelstream run NAME`` runs one).

Each line gives the name, the source, the boundary and the scene's description.
"""

from __future__ import annotations

import argparse


def builtin_names() -> list[str]:
    """Names of the scenes shipped in ``gelstream/scenes``."""
    from importlib.resources import files
    from pathlib import Path

    return sorted(p.stem for p in Path(str(files("gelstream") / "scenes")).glob("*.toml"))


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``gelstream scenes``."""
    p = subparsers.add_parser("scenes", help="list the built-in scenes (run one with: gelstream run NAME)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print one line per built-in scene."""
    from gelstream.stream.scene import builtin_scene_path, load_scene

    names = builtin_names()
    width = max(len(n) for n in names)
    for name in names:
        path = builtin_scene_path(name)
        try:
            scene = load_scene(path)
            what = f"{scene.source.kind}, {scene.boundary.kind} — {scene.description}"
        except Exception as err:  # a scene that needs a file (tiff-replay) still gets its line
            what = f"(needs its input: {str(err).splitlines()[0]})"
        print(f"{name:<{width}}  {what}")
    print(f"\nrun one with: gelstream run NAME --out DIR   (files: {builtin_scene_path(names[0]).parent})")
    return 0
