"""The output folder of a run: created with a clear error, and held by one run at a time.

A run holds an exclusive ``flock`` on ``OUT/.gelstream.lock`` from before it
looks at existing outputs until its stages have exited. A second run on the
same folder is refused at once, ``--overwrite`` or not, so it can neither
mix its log into the first run's ``run.log`` nor delete the first run's files
mid-run. The kernel drops the lock when the holder dies, so a killed run
leaves no stale lock behind (the file itself stays; it is harmless).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from types import TracebackType

from gelstream.errors import ConfigError, OutputExistsError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows: no advisory locks; the folder is not guarded
    fcntl = None  # type: ignore[assignment]

LOCK_NAME = ".gelstream.lock"


class OutputBusyError(OutputExistsError):
    """Another run holds the output folder."""


def prepare_out_dir(out_dir: str | Path) -> Path:
    """Create ``out_dir`` (and parents) or raise a `ConfigError` naming ``--out``, the problem and the fix."""
    path = Path(out_dir)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--out {path} is a file, not a folder: give a folder (it is created if needed)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (NotADirectoryError, FileExistsError):
        raise ConfigError(f"--out {path}: a part of that path is a file: give a folder path") from None
    except PermissionError:
        raise ConfigError(f"--out {path} cannot be created here (permission denied): choose a folder you can "
                          "write") from None
    except OSError as err:
        raise ConfigError(f"--out {path} cannot be created ({err.strerror}): choose another folder") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {path} is not writable by this user: choose a folder you can write")
    return path


class OutputLock:
    """Exclusive hold of an output folder for the whole run (a context manager).

    Parameters
    ----------
    out_dir : path
        The run's output folder (must exist: see `prepare_out_dir`).
    """

    def __init__(self, out_dir: str | Path) -> None:
        self.path = Path(out_dir) / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> OutputLock:
        """Take the lock or raise `OutputBusyError` naming the holder."""
        if fcntl is None:  # pragma: no cover
            return self
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 200).decode(errors="replace").strip() or "another process"
            os.close(fd)
            raise OutputBusyError(
                f"{self.path.parent} is in use by a running gelstream run ({holder}): wait for it to end or "
                "choose another --out (--overwrite never takes the folder of a running run)"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()}, since {time.strftime('%Y-%m-%d %H:%M:%S')}".encode())
        self._fd = fd
        return self

    @property
    def fd(self) -> int | None:
        """The held lock's descriptor (None when not held)."""
        return self._fd

    def release(self) -> None:
        """Give the folder back (idempotent)."""
        if self._fd is None:
            return
        # the file stays: unlinking it would let a waiting opener and a new creator both hold "the" lock
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()
