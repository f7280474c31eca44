"""What every stage process shares: stop flags, logging, versions, sending with a stop check."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import zmq

from gelstream.errors import ProtocolError

from .messages import Message, decode

_DISTRIBUTIONS = (
    "gelstream", "numpy", "scipy", "pyzmq", "h5py", "rerun-sdk", "pydantic",
    "opencv-python-headless", "scikit-image", "numba", "tifffile",
)  # fmt: skip


MAX_PENDING = 64
"""Out-of-order messages the aggregator holds before it skips a missing seq (reported as a gap)."""

UNCONFIRMED_WINDOW = MAX_PENDING // 2
"""The source hands out no new pair more than this many seqs past the oldest one the aggregator
has not confirmed, so the aggregator never holds more than about this many out of order while a
dead worker's pairs are re-sent: the gap is filled, never skipped."""


PROFILE_ENV = "GELSTREAM_PROFILE_DIR"
"""When set, a stage's main thread runs under cProfile and writes ``<dir>/<stage>-<pid>.prof`` (tools/bench_live
--profile; off in real runs)."""


@contextlib.contextmanager
def profiled(stage: str) -> Iterator[None]:
    """Run the body under cProfile when `PROFILE_ENV` names a folder (else do nothing)."""
    folder = os.environ.get(PROFILE_ENV)
    if not folder:
        yield
        return
    import cProfile

    prof = cProfile.Profile()
    prof.enable()
    try:
        yield
    finally:
        prof.disable()
        prof.dump_stats(os.path.join(folder, f"{stage}-{os.getpid()}.prof"))


def package_versions() -> dict[str, str]:
    """Versions of the packages a run depends on (and of libzmq and Python)."""
    out = {}
    for dist in _DISTRIBUTIONS:
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "absent"
    out["libzmq"] = zmq.zmq_version()
    out["python"] = sys.version.split()[0]
    return out


def new_run_id() -> str:
    """A fresh run identifier: UTC time plus 8 random hex digits."""
    return time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + "-" + uuid.uuid4().hex[:8]


class StopFlag:
    """Set by SIGINT/SIGTERM (when installed) or when the parent process is gone."""

    def __init__(self, *, parent_pid: int | None = None) -> None:
        self.reason: str | None = None
        self.parent_pid = parent_pid

    def install(self) -> None:
        """Route SIGINT and SIGTERM to this flag (main thread only)."""
        def handler(signum: int, _frame: Any) -> None:
            self.reason = "interrupted"

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def __bool__(self) -> bool:
        if self.reason is None and self.parent_pid is not None and os.getppid() != self.parent_pid:
            self.reason = "interrupted"  # the supervisor died: shut down like on SIGTERM
        return self.reason is not None


def stage_logger(name: str) -> logging.Logger:
    """The logger of a stage (configured by `configure_logging` in stage processes)."""
    return logging.getLogger(f"gelstream.{name}")


def configure_logging(*, prefix: str = "", debug: bool = False) -> None:
    """One line per record on stderr, each starting with ``prefix`` (the stage's name in run.log)."""
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.INFO,
        format=f"{prefix}%(asctime)s %(name)s %(levelname)s %(message)s",
        stream=sys.stderr,
        force=True,
    )


def send_or_stop(sock: zmq.Socket, parts: list[Any], stop: StopFlag, *, timeout_s: float | None = None) -> bool:
    """Send a multipart message, waiting for room (backpressure) but giving up when ``stop`` is set.

    Returns
    -------
    bool
        True if sent; False if stopped or ``timeout_s`` passed first.
    """
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        try:
            sock.send_multipart(parts, flags=zmq.NOBLOCK, copy=False)
            return True
        except zmq.Again:
            pass
        if stop or (deadline is not None and time.monotonic() > deadline):
            return False
        sock.poll(100, zmq.POLLOUT)


BAD_KEYS = {
    "part": "bad_parts",
    "topic": "bad_topic",
    "JSON": "bad_json",
    "schema_version": "bad_schema_version",
    "bytes but dtype": "bad_buffer_size",
    "buffers but": "bad_buffer_count",
    "field": "bad_header_field",
    "nests deeper": "bad_json_depth",
    "values": "bad_json_size",
    "int64": "bad_json_value",
    "non-finite": "bad_json_value",
    "cannot hold": "bad_json_value",
    "rejected": "bad_header_field",
    "bytes, more than": "bad_header_size",
}


def classify(err: ProtocolError) -> str:
    """The run-stop counter name of a protocol error."""
    key = getattr(err, "key", None)  # a codec rule names its own counter
    if key:
        return key
    text = str(err)
    for key, name in BAD_KEYS.items():
        if key in text:
            return name
    return "bad_other"


def receive(sock: zmq.Socket, counts: Counter, log: logging.Logger, *, where: str) -> Message | None:
    """Receive and decode one message; a bad one is logged in one line, counted, and dropped."""
    return decode_counted(sock.recv_multipart(copy=False), counts, log, where=where)


def decode_counted(parts: list[Any], counts: Counter, log: logging.Logger, *, where: str) -> Message | None:
    """Decode received parts; a bad message is logged in one line, counted, and dropped (None)."""
    try:
        return decode(parts)
    except ProtocolError as err:
        count_bad(err, counts, log, where=where)
        return None


def count_bad(err: ProtocolError, counts: Counter, log: logging.Logger, *, where: str) -> None:
    """Log a bad message in one line and count it (its `classify` key and ``bad_messages``)."""
    key = classify(err)
    counts[key] += 1
    counts["bad_messages"] += 1
    log.warning("bad message on %s dropped (%s): %s", where, key, err)
