"""Start a pipeline's local stages as forks of the supervisor, which imports the stack once.

Started as fresh interpreters, the source, the workers and the aggregator each import the stack
(numpy, scipy, numba, OpenCV, h5py, pyzmq, gelstream) at the same moment: four imports on two cores,
2-3x one import before the first pair. Forked from the supervisor (`fork_stage`) after it has imported
their modules (`preload`), they start with them loaded: the aggregator first, after the part every stage
needs, so that its own imports run on the other core while the supervisor imports what the source and
the workers need. Each child then runs exactly what ``python -m gelstream <stage> ...`` runs
(`gelstream.cli.main` with the same arguments), in its own session, stdin from /dev/null, stdout and
stderr appended to run.log, default signal handlers, no exit handler of the parent's.

Fork only from a single-threaded process that holds no ZeroMQ context or recording (`can_fork`):
`preload` imports nothing that starts threads (not rerun: its runtime's threads would not survive the
fork; the aggregator imports it itself, `preimport_rerun`), and every socket is made in the children.
``GELSTREAM_STAGE_START=spawn`` starts fresh interpreters instead (the way remote stages always start:
``gelstream worker --endpoints ...`` is a plain command).
"""

from __future__ import annotations

import atexit
import importlib
import io
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

START_ENV = "GELSTREAM_STAGE_START"
"""``fork`` (the default where `can_fork`) or ``spawn`` (fresh interpreters, as before)."""
COMMON = (
    "gelstream.cli",
    "gelstream.commands.aggregator",
    "gelstream.commands.source",
    "gelstream.commands.worker",
    "gelstream.stream.codec",
    "gelstream.stream.curve",
    "gelstream.stream.sockets",
    "gelstream.stream.stage",
    "zmq.utils.monitor",
    "cv2",
    # the aggregator's and the workers' (their analysis and PIV): imported once here, not in both
    "scipy.fft",
    "scipy.linalg",
    "scipy.special",
    "gelstream.analysis.piv_presets",
    "gelstream.analysis.piv_subpixel",
)
"""What the stages import in common (measured: every stage's modules of a replay; the aggregator's and the
workers' shared part too)."""
PRELOAD: dict[str, tuple[str, ...]] = {
    # the aggregator is forked first, after COMMON only: its own imports (h5py, the analysis, rerun) then
    # run on the other core while this process imports the source's and the workers' modules
    "aggregator": (),
    "source": ("gelstream.stream.source_proc", "gelstream.acquisition", "gelstream.acquisition.tiff",
               "gelstream.acquisition.synthetic", "gelstream.acquisition.folder_watch"),
    "worker": ("gelstream.stream.worker", "gelstream.analysis.piv", "gelstream.analysis.kernels"),
}
"""What each stage imports beyond `COMMON`, imported here before it is forked (never rerun)."""


def start_method() -> str:
    """``fork`` or ``spawn``: `START_ENV` when set, else fork where `can_fork`."""
    wanted = os.environ.get(START_ENV, "").strip().lower()
    if wanted == "spawn":
        return "spawn"
    return "fork" if can_fork() else "spawn"


def can_fork() -> bool:
    """True where forking this process leaves the children a sound copy.

    That is: POSIX ``os.fork``, no Python thread but this one, no rerun loaded (its runtime's threads)
    and numba's parallel thread pool never started. The native pools left (OpenBLAS, OpenCV) are
    recreated in a child; a ZeroMQ context of this process would be unusable there, but the stages
    make their own.
    """
    if not hasattr(os, "fork") or sys.platform == "darwin" or threading.active_count() != 1:
        return False  # macOS frameworks are not fork-safe
    if any(name == "rerun_bindings" or name.startswith("rerun_bindings.") for name in sys.modules):
        return False
    parallel = sys.modules.get("numba.np.ufunc.parallel")
    return not getattr(parallel, "_is_initialized", False)


def preload(stage: str | None = None) -> float:
    """Import `COMMON` and what ``stage`` imports (`PRELOAD`), once, in this process; returns the seconds taken."""
    t = time.perf_counter()
    for name in (*COMMON, *PRELOAD.get(stage or "", ())):
        importlib.import_module(name)
    if stage == "worker":
        _start_numba()
    return time.perf_counter() - t


def _start_numba() -> None:
    """numba's CPU target set up, by loading one serial kernel from the cache (~1 s: typing and lowering
    registries, LLVM); a forked worker then loads its parallel kernels in ~0.1 s. No parallel kernel runs
    here: numba's OpenMP thread pool (GNU OpenMP) must be started in the child, never before a fork."""
    import numpy as np

    from gelstream.analysis.kernels import piv_fill_invalid

    u = np.zeros((2, 2))
    piv_fill_invalid(u, u.copy(), np.ones((2, 2), bool), np.ones((2, 2), bool))


def preimport_rerun() -> threading.Thread:
    """Import the rerun sink (rerun and its runtime: the largest import) in a thread, while the stage starts."""
    def run() -> None:
        try:
            importlib.import_module("gelstream.stream.sinks.rerun_sink")
        except Exception:  # the sink's own import, later, reports it
            pass

    th = threading.Thread(target=run, name="import-rerun", daemon=True)
    th.start()
    return th


class ForkedStage:
    """A forked stage, with the part of `subprocess.Popen`'s interface the pipeline uses."""

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None

    def poll(self) -> int | None:
        """The exit status once the stage has ended (negative: killed by that signal), else None."""
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped elsewhere
                self.returncode = -1
                return self.returncode
            if pid == self.pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the end (at most ``timeout`` s, then `TimeoutError`)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"stage pid {self.pid} still running after {timeout} s")
            time.sleep(0.01)
        return self.returncode  # type: ignore[return-value]

    def send_signal(self, sig: int) -> None:
        """Signal the stage (nothing once it has ended)."""
        if self.poll() is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        """SIGTERM."""
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        """SIGKILL."""
        self.send_signal(signal.SIGKILL)


def fork_stage(argv: list[str], log_path: Path, *, close_fds: tuple[int, ...] = ()) -> ForkedStage:
    """Fork a child that runs ``gelstream <argv>`` (as `gelstream.cli.main`) with its output appended to ``log_path``.

    ``close_fds``: descriptors of the parent the child must not hold (the output folder's lock).
    """
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()  # nothing buffered in the parent is written twice
        except (OSError, ValueError):
            pass
    pid = os.fork()
    if pid:
        return ForkedStage(pid, argv)
    status = 1
    try:
        _become_stage(log_path, close_fds)
        from gelstream.cli import main

        status = main(argv)
    except SystemExit as done:
        status = done.code if isinstance(done.code, int) else (0 if done.code is None else 1)
    except BaseException:  # a child never returns into the parent's code
        import traceback

        traceback.print_exc()
    finally:
        try:
            atexit._run_exitfuncs()  # the stage's own exit handlers (the parent's were dropped)
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(status)


def _become_stage(log_path: Path, close_fds: tuple[int, ...]) -> None:
    """In the child: a session of its own, stdio as a fresh stage has it, the parent's handlers dropped."""
    os.setsid()
    for fd in close_fds:
        try:
            os.close(fd)
        except OSError:
            pass
    null = os.open(os.devnull, os.O_RDONLY)
    log = os.open(log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.dup2(null, 0)
    os.dup2(log, 1)
    os.dup2(log, 2)
    os.close(null)
    os.close(log)
    # unbuffered, as ``python -u``: run.log shows each line as it is written
    sys.stdin = io.TextIOWrapper(io.FileIO(0, "r", closefd=False))
    sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), write_through=True, line_buffering=True)
    sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), write_through=True, line_buffering=True,
                                  errors="backslashreplace")
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGCHLD, signal.SIGALRM):
        signal.signal(sig, signal.SIG_DFL)
    signal.signal(signal.SIGPIPE, signal.SIG_IGN)  # as Python sets it at start-up
    atexit._clear()
    sys.argv = ["gelstream"]


def describe(proc: Any) -> str:
    """How a stage was started, for run.log."""
    return "forked" if isinstance(proc, ForkedStage) else "spawned"
