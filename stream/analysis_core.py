"""The aggregator's analysis of one run, message by message in seq order: t = 0 and the online metrics.

One step per recorded message: the uncaging clock takes the frame's signal (the
analysed image's robust mean while a flash is searched for, else the source's
uncaging signal), times become times since uncaging once it is found (the
`OnlineAnalysis` is told so), then a lone frame is observed (its quality and
mask) and a pair is analysed. No sockets and no files: the live aggregator
and the resume replay (`gelstream.stream.resume`) drive the same steps, so a
state rebuilt from run.h5 is the state the live run had.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gelstream.acquisition.checks import robust_mean
from gelstream.analysis.events import Event
from gelstream.analysis.online import OnlineAnalysis, OnlineUpdate, PreparedFrame
from gelstream.analysis.piv_presets import resolve_settings
from gelstream.analysis.uncaging import UncagingClock, UncagingResult
from gelstream.analysis.vectorfield import VectorField

from .scene import Scene


def online_from_scene(scene: Scene, *, interval_s: float) -> OnlineAnalysis:
    """The `OnlineAnalysis` a scene asks for: its ``metrics`` section (`OnlineAnalysis.from_config`), boundary,
    events, pixel size and t = 0."""
    b = scene.boundary
    return OnlineAnalysis.from_config(
        scene.metrics, interval_s=interval_s, boundary=b.kind, events=scene.enabled_events(),
        walls_px=(b.left_wall_px, b.right_wall_px) if b.kind == "pinned" else None,
        pixel_size_um=scene.pixel_size_um, uncaging_time_s=scene.uncaging_offset_s,
        piv_window_px=resolve_settings(scene.piv.preset, scene.piv.window_px).windows[-1],
    )


@dataclass
class Step:
    """What one message did to the analysis.

    Attributes
    ----------
    time_s : float
        The frame's time since uncaging (the source's time while t = 0 is not yet found).
    uncaging : Event or None
        The ``uncaging`` event, when this frame decided t = 0 (then ``offset_s`` is the shift of
        every time written before).
    offset_s : float
        Source time of t = 0 (the clock's offset).
    update : OnlineUpdate or None
        The pair's metrics, maps and events (None for a lone frame, or when the metrics failed).
    error : str or None
        ``"observe: ..."`` or ``"update: ..."`` when the frame checks or the metrics raised.
    """

    time_s: float
    uncaging: Event | None = None
    offset_s: float = 0.0
    update: OnlineUpdate | None = None
    error: str | None = None
    events: list[Event] = field(default_factory=list)


class AnalysisCore:
    """The uncaging clock and the online analysis of one run, fed one message at a time in seq order.

    Parameters
    ----------
    scene : Scene
        The run's scene (metrics, events, how t = 0 is set).
    interval_s : float
        The source's frame interval, s.
    """

    def __init__(self, scene: Scene, *, interval_s: float) -> None:
        self.online = online_from_scene(scene, interval_s=interval_s)
        self.clock = UncagingClock(scene.uncaging_method())

    def step(self, *, index: int, source_time_s: float, uncaging_signal: float | None, image: np.ndarray,
             field: VectorField | None, prepared: PreparedFrame | None = None) -> Step:
        """Take one message: a lone frame (``field`` None) or the pair ending at frame ``index``.

        Parameters
        ----------
        index : int
            The frame's index (the pair's later frame).
        source_time_s : float
            The frame's time as the source gave it, s.
        uncaging_signal : float or None
            The source's uncaging signal of the frame.
        image : numpy.ndarray
            The frame.
        field : VectorField or None
            The pair's displacements; None for a frame without a pair.
        prepared : PreparedFrame, optional
            The frame's image-only analysis done beforehand (`OnlineAnalysis.frame_job`; same results).

        Returns
        -------
        Step
        """
        c = self.clock
        signal = robust_mean(image) if c.method == "flash" and c.searching else uncaging_signal
        found = c.update(index, signal, source_time_s)
        out = Step(time_s=0.0, offset_s=c.offset_s)
        if found is not None:
            out.uncaging = self._uncaging(found)
        out.time_s = c.time_s(source_time_s)
        if field is None:
            try:  # its quality (a flash at the first frame) and its mask, for the next pair
                self.online.observe_frame(image, index=index, prepared=prepared)
            except Exception as err:
                out.error = f"observe: {type(err).__name__}: {err}"
            return out
        try:
            out.update = self.online.update(field, image, index=index, time_s=out.time_s, prepared=prepared)
        except Exception as err:  # one pair the metrics cannot digest must not end the run
            out.error = f"update: {type(err).__name__}: {err}"
            return out
        out.events = list(out.update.events)
        return out

    def _uncaging(self, found: UncagingResult) -> Event:
        c = self.clock
        set_uncaging = getattr(self.online, "set_uncaging", None)
        if set_uncaging is not None:
            set_uncaging(c.frame, c.offset_s)
        detail = (f"{found.method}: rise {found.excess:.4g} over threshold {found.threshold:.4g}, "
                  f"emitted at frame {c.emitted_frame}")
        return Event("uncaging", c.frame, 0.0, found.confidence, detail, emitted_frame=c.emitted_frame)
