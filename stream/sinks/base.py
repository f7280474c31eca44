"""What every output sink provides, and the overwrite rule all of them follow."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from gelstream.analysis.events import Event
from gelstream.errors import OutputExistsError
from gelstream.stream.frame import Frame
from gelstream.stream.results import PairResult


@runtime_checkable
class Sink(Protocol):
    """An output of a run, written incrementally.

    Contract: every ``write_*`` leaves what was written so far readable on
    disk (flushed), so a sink that raises later loses nothing already
    written; `close` is idempotent and never raises for a sink that failed
    earlier. ``path`` is the file written.
    """

    path: Path

    def write_frame(self, frame: Frame) -> None:
        """Record one raw frame (the sink may ignore it)."""
        ...

    def write_result(self, result: PairResult) -> None:
        """Record the analysis of the pair keyed by ``result.index``."""
        ...

    def write_event(self, event: Event) -> None:
        """Record a detected event."""
        ...

    def close(self, run_stop: dict[str, Any]) -> None:
        """Write the run-stop document and close (idempotent)."""
        ...


def metric_value(value: object) -> float:
    """A metric as float; None (not computed) is NaN.

    Raises
    ------
    TypeError
        The value is not a number (the sink counts it and moves on).
    """
    if value is None:
        return float("nan")
    if isinstance(value, bool | int | float) or (hasattr(value, "dtype") and getattr(value, "ndim", 1) == 0):
        return float(value)  # type: ignore[arg-type]
    raise TypeError(f"metric value {value!r} is not a number")


def claim_output(path: Path, *, overwrite: bool) -> Path:
    """Refuse to replace an existing output unless asked; create its folder.

    Parameters
    ----------
    path : Path
        The output file.
    overwrite : bool
        Replace an existing file (``--overwrite``).

    Raises
    ------
    OutputExistsError
        ``path`` exists and ``overwrite`` is False.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} already exists: choose another --out folder or pass --overwrite")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        path.unlink()
    return path
