"""``gelstream keys DIR``: make the CURVE keys folder for stages on several hosts."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``gelstream keys``."""
    p = subparsers.add_parser(
        "keys",
        help="make a CURVE keys folder for stages on several hosts",
        description="Make DIR/server.key(+_secret), DIR/client.key(+_secret) and DIR/authorized/. Copy the folder "
        "to every host (server.key_secret only where the source and aggregator run) and give it as "
        "stream.keys_dir in the scene or --keys DIR to each stage. Add another host's client.key to "
        "DIR/authorized/ to let it in.",
    )
    p.add_argument("dir", type=Path, help="the folder to create (private to this user)")
    p.add_argument("--overwrite", action="store_true", help="replace keys already in DIR")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Create the folder and say what goes where."""
    from gelstream.stream.curve import create_keys

    folder = create_keys(args.dir, overwrite=args.overwrite)
    print(f"wrote CURVE keys to {folder}:\n"
          f"  {folder / 'server.key'}          every host\n"
          f"  {folder / 'server.key_secret'}   only the hosts of the source and the aggregator\n"
          f"  {folder / 'client.key_secret'}   every host (workers, viewers, the stages)\n"
          f"  {folder / 'authorized'}/          public client keys the binders accept\n"
          f"use: stream.keys_dir = \"{folder}\" in the scene, or --keys {folder} for each stage")
    return 0
