"""The ``gelstream`` command line: one entry point, one module per subcommand.

Each module in `gelstream.commands` provides ``add_parser(subparsers)`` and
``run(args) -> int``. Errors exit non-zero with one line on stderr; ``--debug``
shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from gelstream import __version__
from gelstream.errors import GelstreamError

COMMANDS = ["demo", "run", "scenes", "replay", "batch", "sim", "report", "source", "worker", "aggregator", "keys"]


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser with every available subcommand (``only``: with that one alone).

    A command line that names its subcommand builds the parser of that one only, so that a stage
    process does not import every other command (``sim`` lists its scenes from the simulator, numba
    included).
    """
    parser = argparse.ArgumentParser(
        prog="gelstream", description="Real-time streaming analysis of contracting active gels."
    )
    parser.add_argument("--version", action="version", version=f"gelstream {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS if only is None else [only]:
        try:
            module = importlib.import_module(f"gelstream.commands.{name}")
        except ModuleNotFoundError as err:
            if err.name == f"gelstream.commands.{name}":
                continue
            raise
        module.add_parser(sub)
        p = sub.choices.get(name)
        if p is not None and not p.description:
            p.description = _description(module)
    return parser


def _description(module: object) -> str:
    """A subcommand's ``--help`` description: its module docstring (first paragraph, markup removed)."""
    doc = (getattr(module, "__doc__", None) or "").strip().split("\n\n")[0]
    return " ".join(doc.replace("``", "").split())


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    words = sys.argv[1:] if argv is None else list(argv)
    named = next((w for w in words if not w.startswith("-")), None)
    parser = build_parser(only=named if named in COMMANDS else None)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("gelstream: interrupted", file=sys.stderr)
        return 130
    except GelstreamError as err:
        if args.debug:
            raise
        print(f"gelstream: error: {err}", file=sys.stderr)
        return 2
    except Exception as err:
        if args.debug:
            raise
        print(f"gelstream: internal error: {type(err).__name__}: {err} (rerun with --debug)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
