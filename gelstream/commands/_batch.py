"""Re-analyse many recordings on dask.distributed: one task per recording, each a whole pipeline.

A task (`analyse_recording`) runs exactly what ``gelstream replay PATH`` (a TIFF or a folder of TIFFs)
or ``gelstream run SCENE.toml`` (a simulation scene, for a sweep) runs: a `Pipeline` of separate stage
processes, started with `subprocess.Popen` from the dask worker process. Dask's nanny makes its worker
processes daemonic, which forbids `multiprocessing` children but not `subprocess` ones, so this works
in a worker; each stage also watches its parent's pid and stops alone if the worker dies.

`run_batch` submits every task to a `distributed.LocalCluster` on 127.0.0.1 (processes, one thread per
worker, no dashboard) or to an existing scheduler, and collects them with ``as_completed``: a failed
recording is reported with its error and the others go on.
"""

from __future__ import annotations

import logging
import os
import socket
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from gelstream.errors import ConfigError, GelstreamError, OutputExistsError, bad_value
from gelstream.stream.pipeline import OUTPUT_NAMES

SCENE_SUFFIXES = (".toml", ".json")
"""Paths with these suffixes are scene files (``gelstream run``); anything else is a recording to replay."""


@dataclass(frozen=True)
class Recording:
    """One task of a batch.

    Attributes
    ----------
    name : str
        Output subfolder, unique within the batch.
    path : str
        Absolute path of the TIFF, the folder of TIFFs or the scene file.
    kind : {'tiff', 'scene'}
        Replayed like ``gelstream replay`` or run like ``gelstream run``.
    out_dir : str
        ``DIR/<name>``: gets run.h5, run.rrd and run.log.
    """

    name: str
    path: str
    kind: str
    out_dir: str


def _stem(path: Path) -> str:
    name = path.name
    for suffix in (".ome.tiff", ".ome.tif", ".tiff", ".tif", ".toml", ".json"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)] or name
    return name


def plan_recordings(paths: Sequence[str | Path], out_dir: str | Path, *, overwrite: bool = False,
                    resume: bool = False) -> list[Recording]:
    """One `Recording` per path, named after the file (``-2``, ``-3``... for repeated names).

    Raises
    ------
    ConfigError
        No path given.
    OutputExistsError
        An output of a recording exists and neither ``overwrite`` nor ``resume`` is set (checked before
        anything starts).
    """
    if not paths:
        raise bad_value("PATHS", [], "give one or more TIFF files, folders of TIFFs or scene files")
    out_dir = Path(out_dir).resolve()
    taken: dict[str, int] = {}
    recs = []
    for p in paths:
        path = Path(p).expanduser().resolve()
        stem = _stem(path)
        taken[stem] = taken.get(stem, 0) + 1
        name = stem if taken[stem] == 1 else f"{stem}-{taken[stem]}"
        kind = "scene" if path.suffix.lower() in SCENE_SUFFIXES else "tiff"
        recs.append(Recording(name=name, path=str(path), kind=kind, out_dir=str(out_dir / name)))
    if not overwrite and not resume:
        for r in recs:
            for n in OUTPUT_NAMES:
                if (Path(r.out_dir) / n).exists():
                    raise OutputExistsError(f"{Path(r.out_dir) / n} already exists (recording {r.path}): "
                                            "choose another --out folder or pass --overwrite")
    return recs


def recording_scene(rec: Recording, *, scene_path: str | None = None, interval_s: float | None = None,
                    channel: int | None = None, uncaging_channel: int | None = None):
    """The scene and source pacing of one recording: exactly those of ``replay`` / ``run``.

    Returns
    -------
    (Scene, str or None)
        The scene, and the pacing override (``'max'`` for replays and synthetic scenes: re-analysis goes
        as fast as the workers take frames; None for a lattice scene, which has no pacing).
    """
    from gelstream.commands.replay import replay_scene
    from gelstream.stream.scene import load_scene

    if rec.kind == "scene":
        scene = load_scene(rec.path)
        kind = scene.source.kind
        if kind == "folder_watch":
            raise ConfigError(f"{rec.path}: a folder-watch scene is live acquisition, not a recording: "
                              "give its TIFFs (or the folder) to batch instead")
        return scene, ("max" if kind in ("tiff", "synthetic") else None)
    scene = replay_scene(Path(rec.path), scene_path=Path(scene_path) if scene_path else None, interval_s=interval_s,
                         channel=channel, uncaging_channel=uncaging_channel)
    return scene, "max"


def analyse_recording(rec: Recording, *, scene_path: str | None = None, interval_s: float | None = None,
                      channel: int | None = None, uncaging_channel: int | None = None, overwrite: bool = False,
                      piv_workers: int | None = None, transport: str | None = None,
                      resume: bool = False) -> dict[str, Any]:
    """Run one recording's pipeline (this is the dask task); returns its result row.

    With ``resume``, a recording whose run.h5 exists continues it (`gelstream.stream.resume`: after a
    dask worker, a host or the batch itself died); one already complete is not run again (its row comes
    from its run.h5, ``resumed: "complete"``).

    A recording that cannot be read or run (a `GelstreamError`, naming it) gives a ``failed`` row; any
    other exception propagates (dask logs it and hands it to the client, which reports it the same way).
    """
    import multiprocessing

    from gelstream.stream.pipeline import Pipeline

    t0 = time.monotonic()
    try:
        scene, pacing = recording_scene(rec, scene_path=scene_path, interval_s=interval_s, channel=channel,
                                        uncaging_channel=uncaging_channel)
        h5 = Path(rec.out_dir) / "run.h5"
        again = resume and h5.exists()
        if again:
            from gelstream.stream.resume import inspect_run

            done = inspect_run(h5).run_stop
            if done is not None and done.get("reason") == "completed" and not done.get("gaps"):
                return _row_from_file(rec, h5, t0)
        summary = Pipeline(scene, Path(rec.out_dir), overwrite=overwrite, n_workers=piv_workers,
                           transport=transport, pacing=pacing, progress=False, label=rec.name,
                           resume=again).run(handle_signals=False)
    except GelstreamError as err:  # the recording's own fault: a row, not a traceback in the worker's log
        return {**failed_row(rec, err, on_worker=True), "wall_s": time.monotonic() - t0}
    stop = summary.get("run_stop", {})
    return {
        **asdict(rec), "status": stop.get("reason", "unknown"), "error": None,
        "frames": summary.get("frames", 0), "pairs": summary.get("results", 0), "gaps": stop.get("gaps", []),
        "events": [e["kind"] for e in summary.get("events", [])], "files": summary.get("files", []),
        "wall_s": time.monotonic() - t0, "host": socket.gethostname(), "pid": os.getpid(),
        "daemonic_worker": multiprocessing.current_process().daemon, "resumed": "resumed" if again else None,
    }


def _row_from_file(rec: Recording, h5: Path, t0: float) -> dict[str, Any]:
    """The row of a recording found complete in its run.h5 (``batch --resume``: not run again)."""
    from gelstream.stream.sinks.readback import read_h5

    data = read_h5(h5)
    stop = data["attrs"].get("run_stop") or {}
    files = [str(p) for p in (h5, h5.with_name("run.rrd")) if p.exists()]
    return {
        **asdict(rec), "status": stop.get("reason", "unknown"), "error": None,
        "frames": int(data["frames"]["n_images"]), "pairs": len(data["frames"]["index"]),
        "gaps": stop.get("gaps", []), "events": [e["kind"] for e in data["events"]], "files": files,
        "wall_s": time.monotonic() - t0, "host": socket.gethostname(), "pid": os.getpid(),
        "daemonic_worker": None, "resumed": "complete",
    }


def failed_row(rec: Recording, err: BaseException, *, on_worker: bool = False) -> dict[str, Any]:
    """The result row of a recording whose task raised (``host``/``pid`` known only ``on_worker``)."""
    text = str(err) or type(err).__name__
    if not isinstance(err, GelstreamError):
        text = f"{type(err).__name__}: {text}"
    return {**asdict(rec), "status": "failed", "error": text.splitlines()[0], "frames": 0, "pairs": 0,
            "gaps": [], "events": [], "files": [], "wall_s": None,
            "host": socket.gethostname() if on_worker else None, "pid": os.getpid() if on_worker else None,
            "daemonic_worker": None}


def local_cluster(n_workers: int):
    """A `distributed.LocalCluster` for batches: processes, one thread each, on 127.0.0.1, no dashboard."""
    from distributed import LocalCluster

    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address=None, silence_logs=logging.ERROR)


def run_batch(recordings: Sequence[Recording], *, scheduler: str | None = None, n_workers: int | None = None,
              progress: bool = True, on_done: Callable[[dict[str, Any]], None] | None = None,
              connect_timeout_s: float = 20.0, **task_options: Any) -> list[dict[str, Any]]:
    """Analyse every recording on dask.distributed; returns one row per recording, in the given order.

    Parameters
    ----------
    recordings : sequence of Recording
        From `plan_recordings`.
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``); default a `local_cluster`.
    n_workers : int, optional
        Worker processes of the local cluster (each runs one recording at a time); default
        ``max(1, cores // 2)`` (see docs: a pipeline already keeps more than one core busy).
    progress : bool
        A tqdm bar over recordings on stderr.
    on_done : callable, optional
        Called with each row as its recording finishes (completion order).
    connect_timeout_s : float
        How long to wait for ``scheduler`` to answer.
    **task_options
        Passed to `analyse_recording` (scene_path, interval_s, channel, uncaging_channel,
        overwrite, piv_workers, transport, resume).
    """
    from distributed import Client, as_completed
    from tqdm import tqdm

    if n_workers is not None and not 1 <= n_workers <= 256:
        raise bad_value("--workers", n_workers, "give 1 to 256 dask worker processes")
    cluster = None
    if scheduler:
        try:
            client = Client(scheduler, timeout=f"{connect_timeout_s}s")
        except OSError as err:
            raise bad_value("--scheduler", scheduler, f"no dask scheduler answered there ({err}): start one with "
                            "'dask scheduler' or leave --scheduler out for a local cluster") from None
    else:
        cluster = local_cluster(n_workers or max(1, (os.cpu_count() or 2) // 2))
        client = Client(cluster)
    rows: dict[str, dict[str, Any]] = {}
    bar = None
    futures: list[Any] = []
    try:
        token = uuid.uuid4().hex[:8]
        by_key = {}
        for rec in recordings:
            fut = client.submit(analyse_recording, rec, key=f"gelstream-batch-{rec.name}-{token}", pure=False,
                                **task_options)
            by_key[fut.key] = rec
            futures.append(fut)
        bar = tqdm(total=len(futures), desc="batch", unit="recording", disable=not progress)
        for fut in as_completed(futures):
            rec = by_key[fut.key]
            try:
                row = fut.result()
            except Exception as err:  # a failed recording is reported; the others go on
                row = failed_row(rec, err)
            rows[rec.name] = row
            bar.update(1)
            if on_done is not None:
                on_done(row)
    except BaseException:  # Ctrl-C or SIGTERM: cancel what is left; the local cluster's close stops its
        # workers, and each running pipeline's stages see their parent go and close their files
        client.cancel([f for f in futures if not f.done()])
        raise
    finally:
        if bar is not None:
            bar.close()
        client.close()
        if cluster is not None:
            cluster.close()
    return [rows[r.name] for r in recordings]
