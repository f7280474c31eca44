"""Frame sources: TIFF replay, folder watch, the simulated camera and the lattice simulation.

`open_source` builds the source a scene asks for; every source follows the
`FrameSource` protocol (``acquisition/base.py``) and yields `Frame` objects.
Frames with NaN/inf pixels or no contrast are yielded and counted in the
source's ``counts`` (see ``acquisition/checks.py``), never silently dropped.
"""

from __future__ import annotations

from gelstream.acquisition.base import FrameSource
from gelstream.acquisition.checks import frame_flags, natural_key
from gelstream.acquisition.folder_watch import FolderWatchSource
from gelstream.acquisition.pacing import PACING_MODES, Pacer
from gelstream.acquisition.synthetic import SyntheticSource
from gelstream.acquisition.tiff import TiffInfo, TiffSource, probe_tiff
from gelstream.contract.scene import Scene
from gelstream.errors import bad_value

__all__ = [
    "PACING_MODES",
    "FolderWatchSource",
    "FrameSource",
    "Pacer",
    "SyntheticSource",
    "TiffInfo",
    "TiffSource",
    "frame_flags",
    "natural_key",
    "open_source",
    "probe_tiff",
]


def open_source(scene: Scene, *, pacing: str | None = None, speed: float | None = None) -> FrameSource:
    """Build the frame source a scene describes.

    Parameters
    ----------
    scene : Scene
        The validated scene; ``scene.source.kind`` picks the source.
    pacing : {'realtime', 'speed', 'max'}, optional
        Overrides the scene's pacing (replay and synthetic sources). Giving
        ``speed`` alone implies ``'speed'``.
    speed : float, optional
        Replay speed multiplier (``--speed X``).

    Returns
    -------
    FrameSource

    Raises
    ------
    ConfigError
        A pacing this source cannot do.
    InputError
        The source's files cannot be read (one line naming file and problem).
    """
    src = scene.source
    if pacing is None and speed is not None:
        pacing = "speed"
    if speed is not None and not speed > 0:
        raise bad_value("speed", speed, "give a replay speed multiplier > 0")
    if src.kind == "tiff":
        return TiffSource(
            src.path,
            interval_s=scene.interval_s,
            uncaging_time_s=scene.uncaging_offset_s,
            pacing=pacing or src.pacing,
            speed=speed if speed is not None else src.speed_factor,
            time_axis=src.time_axis,
            channel=src.channel,
            uncaging_channel=src.uncaging_channel,
            z_index=src.z_index,
            max_frame_px=src.max_frame_px,
        )
    if src.kind == "folder_watch":
        if pacing not in (None, "realtime"):
            raise bad_value("pacing", pacing, "a folder watch runs at the microscope's pace: leave pacing unset")
        return FolderWatchSource(
            src.path,
            interval_s=scene.interval_s,
            uncaging_time_s=scene.uncaging_offset_s,
            pattern=src.pattern,
            stop_file=src.stop_file,
            timeout_s=src.timeout_s,
            settle_s=src.settle_s,
            poll_s=src.poll_s,
            channel=src.channel,
            uncaging_channel=src.uncaging_channel,
        )
    if src.kind == "synthetic":
        return SyntheticSource(
            src,
            interval_s=scene.interval_s if scene.interval_s is not None else 1.0,
            uncaging_time_s=scene.uncaging_offset_s,
            pacing=pacing,
            speed=speed if speed is not None else 1.0,
        )
    if src.kind == "lattice":
        from gelstream.acquisition.lattice import LatticeSource  # written with the simulation (sim/)

        return LatticeSource(scene)
    raise bad_value("source.kind", src.kind, "choose one of tiff, folder_watch, synthetic, lattice")
