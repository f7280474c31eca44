"""The git commit run.h5 records (``git_commit``), found in a thread while the aggregator starts."""

from __future__ import annotations

import subprocess
import threading
from pathlib import Path

_found: dict[str, str | None] = {}
_done = threading.Event()
_started = threading.Lock()
_thread: list[threading.Thread] = []


def git_commit() -> str | None:
    """The commit of the checkout this package runs from (``+dirty`` when modified), else None."""
    here = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return f"{sha}+dirty" if dirty else sha or None


def prefetch() -> None:
    """Start finding the commit in a thread (two ``git`` runs, ~50 ms that run.h5's creation would wait for)."""
    with _started:
        if _thread:
            return

        def run() -> None:
            try:
                _found["commit"] = git_commit()
            finally:
                _done.set()

        _thread.append(threading.Thread(target=run, name="git-commit", daemon=True))
        _thread[0].start()


def prefetched_git_commit() -> str | None:
    """`git_commit`, from the `prefetch` thread when one was started (waits for it), else found now."""
    if not _thread:
        return git_commit()
    _done.wait(15)
    return _found.get("commit")
