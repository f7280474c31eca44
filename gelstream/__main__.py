"""``python -m gelstream``: the command line, after checking that this is the gelstream the parent runs.

A pipeline starts its stages as ``python -P -m gelstream <stage>`` and sets
``GELSTREAM_PARENT_PACKAGE`` to the folder of the ``gelstream`` it imported
itself. If this process found another copy (a leftover ``site-packages/gelstream``
folder that became a namespace package, an old checkout on ``PYTHONPATH``),
it stops with one line that names both and says how to fix the install,
instead of a traceback from deep inside the wrong copy.
"""

import os
import sys

import gelstream

PARENT_ENV = "GELSTREAM_PARENT_PACKAGE"  # = gelstream.PARENT_PACKAGE_ENV, spelled out: a wrong copy may lack it


def _log_prefix(argv: list[str]) -> str:
    for i, arg in enumerate(argv):
        if arg == "--log-prefix" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--log-prefix="):
            return arg.split("=", 1)[1]
    return ""


def package_mismatch(expected: str | None) -> str | None:
    """Why the imported ``gelstream`` is not the expected one, or None when it is."""
    found_file = getattr(gelstream, "__file__", None)
    if found_file is None or not hasattr(gelstream, "__version__"):
        portions = [str(p) for p in getattr(gelstream, "__path__", [])]
        return (
            f"this process imported gelstream as a namespace package from {', '.join(portions) or '?'} "
            "(a leftover folder without __init__.py, e.g. from an earlier `pip install .`), not the installed "
            f"package{f' at {expected}' if expected else ''}: remove that folder "
            f"(rm -r {portions[0] if portions else 'it'}) or reinstall in this environment "
            "(pip install --force-reinstall -e . or pip install --force-reinstall .)"
        )
    found = os.path.dirname(os.path.realpath(found_file))
    if expected and os.path.realpath(expected) != found:
        return (
            f"this stage imported gelstream from {found}, but the command that started it runs the copy at "
            f"{expected}: another copy comes first on the path (check PYTHONPATH and leftover folders in "
            "site-packages), or reinstall with pip install --force-reinstall in the environment you run"
        )
    return None


def _main() -> int:
    problem = package_mismatch(os.environ.get(PARENT_ENV))
    if problem is not None:
        print(f"{_log_prefix(sys.argv)}gelstream: error: {problem}", file=sys.stderr, flush=True)
        return 2
    from gelstream.cli import main

    return main()


sys.exit(_main())
