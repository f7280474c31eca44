"""Output sinks of a run: ``run.h5`` (the archive) and ``run.rrd`` (for the rerun viewer).

`open_sinks` builds the sinks a scene asks for. Only ``rerun_sink`` imports
rerun, and it is imported only when the scene wants a recording.
"""

from __future__ import annotations

import os
from pathlib import Path

from gelstream.errors import bad_value
from gelstream.stream.scene import Scene
from gelstream.stream.sinks.background import BackgroundSink
from gelstream.stream.sinks.base import Sink, claim_output
from gelstream.stream.sinks.hdf5_sink import BLOCK_ROWS, HDF5_SCHEMA_VERSION, Hdf5Sink

__all__ = ["BLOCK_ROWS", "HDF5_SCHEMA_VERSION", "BackgroundSink", "Hdf5Sink", "Sink", "claim_output", "open_sinks"]

HDF5_NAME = "run.h5"
RERUN_NAME = "run.rrd"
RERUN_DELAY_ENV = "GELSTREAM_RERUN_SINK_DELAY_S"
"""Seconds the rerun sink sleeps per image set: a slow sink on purpose (tests, benchmarks); unset in real runs."""


def open_sinks(
    out_dir: Path, scene: Scene, *, run_id: str, versions: dict[str, str], overwrite: bool, has_truth: bool,
    frame_shape: tuple[int, ...] | None = None, frame_dtype: str | None = None, block_rows: int = 1,
) -> list[Sink]:
    """Create the sinks of a run in ``out_dir`` per ``scene.outputs``.

    Parameters
    ----------
    out_dir : Path
        Output folder (created if missing); files ``run.h5`` and ``run.rrd``.
    scene : Scene
        ``outputs.hdf5`` / ``outputs.rerun`` choose the sinks.
    run_id : str
        The run's id, stored in both.
    versions : dict[str, str]
        Package versions, stored in ``run.h5``.
    overwrite : bool
        Replace existing files (``--overwrite``).
    has_truth : bool
        The source carries ground truth: ``run.h5`` gets ``/truth``.
    frame_shape, frame_dtype : optional
        The frames' shape and dtype from the run start: ``run.h5`` is then complete
        for SWMR readers from its creation.
    block_rows : int
        ``run.h5``'s pair rows per block write (`Hdf5Sink`; the aggregator's: `BLOCK_ROWS`, at most
        `hdf5_sink.BLOCK_S` late); 1: each pair written in its ``write_result``.

    Returns
    -------
    list[Sink]
        In the order HDF5 (inline: the archive is never dropped from), rerun (a `BackgroundSink`:
        its own thread, images dropped and counted when it falls behind, numbers never).

    Raises
    ------
    OutputExistsError
        An output exists and ``overwrite`` is False (checked for every file
        before any is created, so nothing is touched).
    ConfigError
        ``out_dir`` is a file.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise bad_value("--out", str(out_dir), "give a folder for run.h5 and run.rrd, not a file")
    wanted = [name for name, on in ((HDF5_NAME, scene.outputs.hdf5), (RERUN_NAME, scene.outputs.rerun)) if on]
    if not overwrite:
        for name in wanted:
            claim_output(out_dir / name, overwrite=False)
    sinks: list[Sink] = []
    try:
        if scene.outputs.hdf5:
            sinks.append(
                Hdf5Sink(
                    out_dir / HDF5_NAME,
                    scene,
                    run_id=run_id,
                    versions=versions,
                    overwrite=overwrite,
                    has_truth=has_truth,
                    frame_shape=frame_shape,
                    frame_dtype=frame_dtype,
                    block_rows=block_rows,
                )
            )
        if scene.outputs.rerun:
            # behind a bounded queue in its own thread: a slow recording or viewer never stalls the analysis
            delay_s = float(os.environ.get(RERUN_DELAY_ENV, "0") or 0)
            sinks.append(_rerun_sink(out_dir / RERUN_NAME, scene, run_id=run_id, overwrite=overwrite, delay_s=delay_s))
    except BaseException:
        for sink in sinks:
            sink.close({"reason": "error", "detail": "a sink could not be opened"})
        raise
    return sinks


def _rerun_sink(path: Path, scene: Scene, *, run_id: str, overwrite: bool, delay_s: float) -> BackgroundSink:
    """The rerun sink behind its queue; a file-only recording is opened in the queue's thread once the first pair
    is written (or `background.OPEN_AFTER_S` after the start: rerun's import and the file, ~0.5 s, neither on the
    path to the first pair nor competing with it for the interpreter; the aggregator holds run.h5's rows back
    until it is open), a live one (``rerun_serve``) here, so that its server is up, or its error raised, before
    the run starts."""
    def make() -> Sink:
        from gelstream.stream.sinks.rerun_sink import RerunSink

        return RerunSink(path, scene, run_id=run_id, overwrite=overwrite, delay_s=delay_s)

    if scene.outputs.rerun_serve:
        return BackgroundSink(make(), name="rerun")
    return BackgroundSink.deferred(make, path, name="rerun")
