"""Where numba keeps its ``cache=True`` files: a per-user cache folder, never the installed package.

numba's default is a ``__pycache__`` folder beside each source file. For an
installed gelstream that is ``site-packages/gelstream/...``: files pip never
recorded, which survive ``pip uninstall`` and turn the leftover folder into a
namespace package that shadows a later editable install. So unless the user
set ``NUMBA_CACHE_DIR`` (respected as is), the cache goes to

- ``$XDG_CACHE_HOME/gelstream/numba`` (default ``~/.cache/gelstream/numba``) on Linux and other POSIX systems,
- ``~/Library/Caches/gelstream/numba`` on macOS,
- ``%LOCALAPPDATA%\\gelstream\\numba`` on Windows,

or, when that folder cannot be created, ``<tempdir>/gelstream-numba-<user>``.
The first run compiles once; later runs load the compiled kernels from there.

This module imports nothing but the standard library: it runs when
``gelstream`` is imported, before any subpackage imports numba.
"""

from __future__ import annotations

import getpass
import os
import sys
import tempfile
from pathlib import Path

ENV = "NUMBA_CACHE_DIR"


def user_cache_root() -> Path:
    """The platform's per-user cache folder (not created)."""
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(Path.home() / "AppData" / "Local")
        return Path(base)
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches"
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")


def _writable_dir(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(path, os.W_OK | os.X_OK)


def default_numba_cache_dir() -> Path:
    """The folder gelstream gives numba when ``NUMBA_CACHE_DIR`` is not set (created if needed)."""
    preferred = user_cache_root() / "gelstream" / "numba"
    if _writable_dir(preferred):
        return preferred
    try:
        user = getpass.getuser()
    except Exception:  # no user name on this system (e.g. a container with an unknown uid)
        user = str(os.getuid()) if hasattr(os, "getuid") else "user"
    fallback = Path(tempfile.gettempdir()) / f"gelstream-numba-{user}"
    fallback.mkdir(parents=True, exist_ok=True)
    return fallback


def configure_numba_cache() -> str:
    """Point numba's cache at the per-user folder unless ``NUMBA_CACHE_DIR`` is set; return the folder.

    Safe to call more than once. If numba was imported before gelstream, its
    already-read configuration is updated too.
    """
    chosen = os.environ.get(ENV)
    if not chosen:
        chosen = str(default_numba_cache_dir())
        os.environ[ENV] = chosen
    numba_config = sys.modules.get("numba.core.config")
    if numba_config is not None and getattr(numba_config, "CACHE_DIR", "") != chosen:
        numba_config.CACHE_DIR = chosen
    return chosen
