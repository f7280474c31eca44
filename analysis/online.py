"""Incremental (per frame pair) analysis driven by the aggregator.

`OnlineAnalysis` keeps the state the metrics need (accumulations, correlation
history, baselines, detectors) and returns, per update, the scalar metrics,
the maps and any events detected. A scene runs only what it asks for: a free
scene has no wall detector; with ``order``, ``intermittency`` or
``boundary_strain`` off those metrics are NaN and nothing is computed for them.

Times passed to `OnlineAnalysis.update` are seconds since uncaging (negative
before the flash), as ``/frames/time_s`` in run.h5.
"""

from __future__ import annotations

import logging
import math
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from operator import attrgetter
from typing import Any

import numpy as np
from scipy import ndimage

from gelstream.errors import bad_value

from .accumulate import LagrangianAccumulator, PaperAccumulator
from .boundary_strain import BoundaryStrain
from .events import EVENT_KINDS, Event
from .frame_quality import FrameQuality, FrameStats, frame_stats
from .intermittency import CorrelationHistory
from .noise import anisotropy_floor as noise_anisotropy_floor
from .noise import hencky_step_noise_sd, piv_noise_px
from .order import strain_order
from .outline_motion import outline_motion, range_px
from .pathways import MASK_EVENTS, WALL_EVENTS, PathwayDetector, WallDetachmentDetector
from .segmentation import Segmentation, segment_gel
from .strain import nanmean_or_nan, strain_field
from .stress import activity, decay_rates_around, moments, stress, t_relax, tensor_activity_and_moments
from .timing import STALL_REASON_CODES, PhaseTracker, StallDetector, rise_time
from .vectorfield import VectorField

log = logging.getLogger(__name__)

METRIC_NAMES = (
    "hencky_areal", "hencky_areal_cum", "hencky_paper", "hencky_paper_cum", "boundary_hencky_cum",
    "boundary_hencky_paper_cum", "gel_area_um2", "cos2theta", "q_abs", "q_abs_noise_floor", "nematic_order",
    "nematic_order_weighted", "nematic_order_noise_floor", "n_directed", "n_no_direction", "anisotropy_floor",
    "piv_noise_px", "linear_contractility", "kurtosis", "activity", "stress_m_ee", "stress_m_ed", "stress_m_dd",
    "valid_fraction", "n_no_gradient", "n_invalid_j", "n_lost_points", "phase",
    "bad_pair", "outline_motion_px", "outline_unexplained_px", "unfollowed_pair",
)
"""Every per-pair metric `OnlineAnalysis.update` returns (NaN when not computed)."""


STEP_SD_FLOOR = 1e-5
"""Smallest SD of the per-pair mean step strain used by the stall test (a noiseless baseline)."""
BOUNDARY_SD_FLOOR = 1e-3
"""Smallest SD of the boundary strain used by the stall test (segmentation is quantised to ~0.1 %)."""


@dataclass(frozen=True)
class OnlineUpdate:
    """What one `OnlineAnalysis.update` returns.

    Attributes
    ----------
    metrics : dict[str, float]
        Scalars for ``/metrics/<name>`` (NaN where undefined); the keys are `METRIC_NAMES`.
    maps : dict[str, numpy.ndarray]
        Per-pair maps: ``exx``, ``eyy``, ``exy``, ``hencky_areal`` (step), ``hencky_areal_cum_field``
        (Lagrangian, on the first frame's grid), float32 on the PIV grid; ``gel_mask`` (uint8 on
        the image grid) when segmentation runs.
    events : list[Event]
        Events detected at this update.
    """

    metrics: dict[str, float]
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    events: list[Event] = field(default_factory=list)


@dataclass(frozen=True)
class PreparedFrame:
    """A frame's image-only analysis done beforehand (`OnlineAnalysis.frame_job`).

    Attributes
    ----------
    stats : FrameStats
        `frame_quality.frame_stats` of the frame.
    seg : Segmentation or None
        `segmentation.segment_gel` of the frame with ``walls_px`` (None when the run does not segment).
    walls_px : tuple of float or None
        The walls the mask was made with.
    """

    stats: FrameStats
    seg: Segmentation | None
    walls_px: tuple[float, float] | None


@dataclass(frozen=True)
class PrepareFrame:
    """A callable: `PreparedFrame` of one image with the run's segmentation settings (pure: any thread)."""

    image: np.ndarray
    segment: bool
    walls_px: tuple[float, float] | None
    smooth_px: float
    min_contrast: float
    edge: str = "half_step"

    def mask(self) -> Segmentation:
        """The frame's mask (and, for the ``half_step`` edge, its half-step area)."""
        return segment_gel(self.image, walls_px=self.walls_px, smooth_px=self.smooth_px,
                           min_contrast=self.min_contrast, half_step_area=self.edge == "half_step")

    def __call__(self) -> PreparedFrame:
        return PreparedFrame(frame_stats(self.image), self.mask() if self.segment else None, self.walls_px)


CONFIG_KEYS: dict[str, str] = {
    "strain_fit_k": "strain_fit_k", "j_min": "j_min", "anisotropy_floor": "anisotropy_floor",
    "anisotropy_floor_noise_sd": "anisotropy_floor_noise_sd", "order": "order", "intermittency": "intermittency",
    "history_frames": "intermittency_history_frames", "intermittency_field": "intermittency_field",
    "intermittency_snr_min": "intermittency_snr_min", "boundary_strain": "boundary_strain",
    "segmentation_smooth_px": "segmentation_smooth_px", "segmentation_min_contrast": "segmentation_min_contrast",
    "segmentation_edge": "segmentation_edge",
    "stall_k_sd": "stall_k_sd", "stall_m_frames": "stall_m_frames", "baseline_frames": "baseline_frames",
    "G": "stress_model.G", "eta": "stress_model.eta", "zeta": "stress_model.zeta",
    "beta_per_s": "stress_model.beta_per_s", "stress_tensor": "stress_model.tensor",
}  # fmt: skip
"""Keyword argument of `OnlineAnalysis` -> the attribute path of the scene's ``metrics`` (`MetricsConfig`) that
sets it: the one place the two meet (`OnlineAnalysis.from_config`; tests check that every field is here and
that the defaults agree)."""


class OnlineAnalysis:
    """Per-pair metrics with the state they need, configured once per run.

    A run builds it with `from_config` from the scene's ``metrics`` (`gelstream.contract.scene.MetricsConfig`);
    the keyword arguments below are the same knobs for direct use.

    Parameters
    ----------
    interval_s : float
        Frame interval, s.
    boundary : {'pinned', 'free'}
        Boundary kind; a free scene runs no wall detector. Detachment is detected from
        the flow (the gel's normal motion at a wall, relative to the drift) and from the
        masks (the gel edge leaves a wall), whichever comes first
        (`pathways.WallDetachmentDetector`); it is reported once.
    walls_px : tuple of float or None
        Left and right wall columns, px (pinned only).
    events : sequence of str
        Event detectors to run (of `EVENT_KINDS`).
    pixel_size_um : float
        Pixel size, µm (for ``gel_area_um2``).
    uncaging_time_s : float
        Time of the flash from the first frame, s (recorded; the pairs with ``time_s < 0``
        are every detector's baseline, and without any the stall is NaN with its reason).
    strain_fit_k : int
        Odd side of the gradient plane fit.
    j_min : float
        ``det F`` at or below this is invalid (counted in ``n_invalid_j``).
    anisotropy_floor : float
        Absolute lower bound of the anisotropy floor (strain; 1e-6 is below any PIV noise and above
        the float32 roundoff of a field).
    anisotropy_floor_noise_sd : float
        The floor is the larger of ``anisotropy_floor`` and this many Rayleigh scales of the
        anisotropy that the measured PIV noise gives (`noise.anisotropy_floor`); the noise is
        the running median of the pairs' median-test residual estimates inside the gel.
    order : bool
        Compute ``cos2theta``, ``q_abs`` and ``nematic_order``.
    intermittency : bool
        Compute ``kurtosis`` (live: the causal row of the correlation matrix).
    history_frames : int
        Bounded history of the correlation matrix.
    intermittency_field : {'accumulated', 'step'}
        Correlate the accumulated areal Hencky field of each configuration (material points of
        the reference grid that start inside the gel) or the per-step field (the first pair's gel
        windows).
    intermittency_snr_min : float
        Rows whose field SD over the mask is below this many times its SD from noise alone are NaN
        (counted in ``n_low_snr_rows``); 0 turns the check off.
    stress_tensor : bool
        The stress model on the accumulated Green-Lagrange tensor (``activity = <sigma:sigma>``)
        instead of the scalar areal Hencky strain.
    boundary_strain : bool
        Segment the gel and compute ``boundary_hencky_cum``.
    G, eta, zeta, beta_per_s : float
        Stress-model parameters.
    stall_k_sd : float
        Stall threshold in baseline SDs.
    stall_m_frames : int
        Consecutive frames beyond the threshold.
    baseline_frames : int
        Good frames of the mask pathways' geometric baseline (hourglass, ruptures).
    segmentation_smooth_px, segmentation_min_contrast : float
        `segmentation.segment_gel`'s ``smooth_px`` and ``min_contrast`` (a sparse network,
        such as a small rendered lattice, needs a lower contrast than a dense gel).
    segmentation_edge : {"half_step", "threshold"}
        Where the boundary strain's area is measured: inside the gel's edge placed halfway up its
        local step (default; `segmentation.half_step_edge`) or at the threshold's edge. The detectors
        read the threshold's mask either way (docs/detection.md "Where the gel's edge is").
    piv_window_px : float, optional
        The PIV's last window side, px, for fields that do not say (``settings["window_px"]``, as the
        worker's do): the nodes whose window straddles the gel's edge are left out of the strain.
        None: the grid step.
    """

    @classmethod
    def from_config(cls, metrics: Any, **run: Any) -> OnlineAnalysis:
        """The analysis a scene's ``metrics`` section asks for (every knob read through `CONFIG_KEYS`).

        Parameters
        ----------
        metrics : MetricsConfig
            The scene's ``metrics`` (any object with its attributes).
        **run
            The run's own parameters, as for the constructor: ``interval_s`` and optionally ``boundary``,
            ``walls_px``, ``events``, ``pixel_size_um``, ``uncaging_time_s``, ``piv_window_px``.
        """
        knobs = {key: attrgetter(path)(metrics) for key, path in CONFIG_KEYS.items()}
        return cls(**run, **knobs)

    def __init__(
        self,
        *,
        interval_s: float,
        boundary: str = "free",
        walls_px: tuple[float, float] | None = None,
        events: Sequence[str] = (),
        pixel_size_um: float = 1.0,
        uncaging_time_s: float = 0.0,
        strain_fit_k: int = 3,
        j_min: float = 0.05,
        anisotropy_floor: float = 1e-6,
        anisotropy_floor_noise_sd: float = 2.0,
        order: bool = True,
        intermittency: bool = True,
        history_frames: int = 500,
        intermittency_field: str = "accumulated",
        intermittency_snr_min: float = 2.0,
        stress_tensor: bool = False,
        boundary_strain: bool = True,
        G: float = 1.0,
        eta: float = 250.0,
        zeta: float = 10.0,
        beta_per_s: float = 0.01,
        stall_k_sd: float = 3.0,
        stall_m_frames: int = 3,
        baseline_frames: int = 5,
        segmentation_smooth_px: float = 8.0,
        segmentation_min_contrast: float = 1.0,
        segmentation_edge: str = "half_step",
        piv_window_px: float | None = None,
    ) -> None:
        if not (isinstance(interval_s, (int, float)) and math.isfinite(interval_s) and interval_s > 0):
            raise bad_value("interval_s", interval_s, "give the frame interval in seconds (> 0)")
        self._seg_smooth_px = float(segmentation_smooth_px)
        self._seg_min_contrast = float(segmentation_min_contrast)
        self._seg_edge = str(segmentation_edge)
        if piv_window_px is not None and not (math.isfinite(piv_window_px) and piv_window_px > 0):
            raise bad_value("piv_window_px", piv_window_px, "give the PIV's last window side in px (> 0) or None")
        self.piv_window_px = None if piv_window_px is None else float(piv_window_px)
        if boundary not in ("pinned", "free"):
            raise bad_value("boundary", boundary, "choose 'pinned' or 'free'")
        if boundary == "pinned":
            if walls_px is None or len(walls_px) != 2 or not walls_px[0] < walls_px[1]:
                raise bad_value("walls_px", walls_px, "give (left, right) wall columns in px with left < right")
            walls_px = (float(walls_px[0]), float(walls_px[1]))
        elif walls_px is not None:
            raise bad_value("walls_px", walls_px, "a free scene has no walls: drop walls_px or use boundary='pinned'")
        events = tuple(events)
        unknown = [e for e in events if e not in EVENT_KINDS]
        if unknown:
            raise bad_value("events", unknown, f"choose from {EVENT_KINDS}")
        if "partial_slip" in events and "detachment" not in events:
            raise bad_value("events", list(events), "partial_slip comes from the detachment detector: list "
                            "detachment too")
        if boundary == "free" and any(e in WALL_EVENTS for e in events):
            raise bad_value("events", [e for e in events if e in WALL_EVENTS],
                            "a free scene has no walls: drop detachment/hourglass or use boundary='pinned'")
        if not pixel_size_um > 0:
            raise bad_value("pixel_size_um", pixel_size_um, "give a positive pixel size in µm")
        _validate_k_jmin(strain_fit_k, j_min)
        self.interval_s = float(interval_s)
        self.boundary = boundary
        self.walls_px = walls_px
        self.events = events
        self.pixel_size_um = float(pixel_size_um)
        self.uncaging_time_s = float(uncaging_time_s)
        self.k, self.j_min = int(strain_fit_k), float(j_min)
        self.anisotropy_floor = float(anisotropy_floor)
        if not anisotropy_floor_noise_sd >= 0:
            raise bad_value("anisotropy_floor_noise_sd", anisotropy_floor_noise_sd, "use a non-negative number, e.g. 2")
        self.anisotropy_floor_noise_sd = float(anisotropy_floor_noise_sd)
        if intermittency_field not in ("accumulated", "step"):
            raise bad_value("intermittency_field", intermittency_field, "choose 'accumulated' or 'step'")
        if not intermittency_snr_min >= 0:
            raise bad_value("intermittency_snr_min", intermittency_snr_min, "use a non-negative ratio, e.g. 2")
        self.intermittency_field = intermittency_field
        self.intermittency_snr_min = float(intermittency_snr_min)
        self.stress_tensor = bool(stress_tensor)
        # whole-run histories (their medians are over every pair): compact float64 arrays, 8 bytes a pair
        self._noise_hist = array("d")
        self._pre_sd = array("d")
        self._eps_prev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.do_order, self.do_intermittency, self.do_boundary = bool(order), bool(intermittency), bool(boundary_strain)
        self.stress_params = {"G": float(G), "eta": float(eta), "zeta": float(zeta), "beta_per_s": float(beta_per_s)}
        self.stall_params = {"k_sd": float(stall_k_sd), "m_frames": int(stall_m_frames)}
        self._paper = PaperAccumulator()
        # the scalar metrics need 0.5 ln J only; the tensor stress model needs the composed F
        self._lag = LagrangianAccumulator(compose_f=self.stress_tensor)
        self._corr = CorrelationHistory(history_frames=history_frames) if self.do_intermittency else None
        self._bnd = BoundaryStrain()
        mask_events = tuple(e for e in events if e in MASK_EVENTS)
        self._pathways = (PathwayDetector(enabled=mask_events, walls_px=walls_px,
                                          baseline_frames=max(1, int(baseline_frames)))
                          if mask_events else None)
        self._wall = WallDetachmentDetector(walls_px=walls_px) if "detachment" in events else None
        self._segment = self.do_boundary or bool(mask_events) or self._wall is not None
        self._quality = FrameQuality()
        # stall: the field strain on its per-pair step (a rate), the boundary strain on its level
        self._stall = StallDetector(**self.stall_params, sd_floor=STEP_SD_FLOOR)
        self._stall_boundary = StallDetector(**self.stall_params, sd_floor=BOUNDARY_SD_FLOOR)
        self._emit_stall = "stall_end" in events
        self._phases = PhaseTracker(m_frames=int(stall_m_frames))
        self._prev_seg: Segmentation | None = None
        self._shallow_warned: set[str] = set()
        self._n_unfollowed = 0
        self._series: dict[str, array] = {k: array("d") for k in ("time_s", "hencky_areal", "hencky_areal_cum",
                                                                   "boundary_hencky_cum", "activity", "bad_pair",
                                                                   "m_ee", "m_ed", "m_dd")}
        self._fired: list[Event] = []
        self._pending: list[Event] = []  # found at a late t = 0 (set_uncaging), emitted at the next update
        self.baseline_end_frame: int | None = None  # the uncaging frame once found from the data (set_uncaging)

    def set_uncaging(self, frame: int, offset_s: float) -> None:
        """The uncaging frame was found from the data (`analysis.uncaging`) at the arrival of a later frame.

        Frames before ``frame`` are the baseline (``baseline_end_frame``); the times given so far were
        since the first frame: they are shifted by ``-offset_s`` so that every stored time is since uncaging,
        as are the times of the updates that follow.
        """
        self.baseline_end_frame = int(frame)
        self._series["time_s"] = array("d", [t - float(offset_s) for t in self._series["time_s"]])
        # the detectors' baselines: the pairs before the uncaging; a stall end already passed is emitted next
        hit = self._stall.rebase(offset_s)
        self._stall_boundary.rebase(offset_s)
        if self._wall is not None:
            self._wall.set_baseline_end(frame)
        if hit is not None:
            self._phases.start_contraction()
            if self._emit_stall:
                self._pending.append(self._stall_event(hit))

    # ------------------------------------------------------------------ update
    def frame_job(self, image: np.ndarray) -> PrepareFrame:
        """The image-only work of a frame (its statistics and its mask with today's walls), to run anywhere.

        The aggregator starts it in a thread as the frame arrives and hands the result to `update` or
        `observe_frame` (``prepared=``): they use it as it is when the walls are still the same, else
        segment again, so the metrics are those of the same frame analysed inline.
        """
        walls = self._walls_now() if self._segment else None
        return PrepareFrame(image, self._segment, walls, self._seg_smooth_px, self._seg_min_contrast, self._seg_edge)

    def _frame_parts(self, image: np.ndarray, prepared: PreparedFrame | None) -> tuple[Segmentation | None,
                                                                                     FrameStats | None]:
        """The frame's mask (None when not segmenting) and statistics (None: computed by `FrameQuality`)."""
        if not self._segment:
            return None, None if prepared is None else prepared.stats
        walls = self._walls_now()
        if prepared is not None and prepared.seg is not None and prepared.walls_px == walls:
            return prepared.seg, prepared.stats
        # segmented here: no frame job, or the walls moved since it ran
        seg = PrepareFrame(image, True, walls, self._seg_smooth_px, self._seg_min_contrast, self._seg_edge).mask()
        return seg, None if prepared is None else prepared.stats

    def _boundary_area(self, seg: Segmentation) -> float:
        """The gel's area for the boundary strain: inside the edge `metrics.segmentation_edge` names."""
        return seg.half_step_area_px if self._seg_edge == "half_step" else seg.area_px

    def observe_frame(self, image: np.ndarray, *, index: int, prepared: PreparedFrame | None = None) -> None:
        """Take a frame that arrives without a pair (the first frame): its quality and its mask.

        The aggregator calls it for ``frame`` messages, so that a flash at the first frame
        is judged and the first pair has the earlier frame's mask. ``prepared``: `frame_job`'s result.
        """
        seg, stats = self._frame_parts(image, prepared)
        if seg is not None:
            self._prev_seg = seg
        bad = self._quality.add_frame(image, index=index, gel_area_px=None if seg is None else seg.area_px,
                                      stats=stats).bad
        if seg is not None and self.do_boundary and not bad and self._bnd.last_area is None:
            # the boundary strain starts at the first frame, as the field strain's first pair does
            self._bnd.add(self._boundary_area(seg))

    def update(self, field: VectorField, image: np.ndarray | None, *, index: int, time_s: float,
               prepared: PreparedFrame | None = None) -> OnlineUpdate:
        """Add the pair ending at frame ``index`` (time since uncaging ``time_s``) and return its metrics.

        Parameters
        ----------
        field : VectorField
            Displacements of the pair (index-1, index); one grid per run.
        image : numpy.ndarray or None
            The later frame (for segmentation); None skips the mask metrics for this pair.
        index : int
            Later frame's index.
        time_s : float
            Later frame's time since uncaging, s.
        prepared : PreparedFrame, optional
            The later frame's image-only work done beforehand (`frame_job`); the same metrics as without.

        Returns
        -------
        OnlineUpdate
        """
        nan = float("nan")
        m: dict[str, float] = dict.fromkeys(METRIC_NAMES, nan)
        events: list[Event] = self._pending
        self._pending = []
        maps: dict[str, np.ndarray] = {}
        st = strain_field(field, k=self.k, j_min=self.j_min)

        seg, stats = self._frame_parts(image, prepared) if image is not None else (None, None)
        if seg is not None:
            maps["gel_mask"] = seg.upsampled(np.shape(image))
        frame_bad = False
        if image is not None:
            frame_bad = self._quality.add_frame(image, index=index, gel_area_px=None if seg is None else seg.area_px,
                                                stats=stats).bad
        pair_bad, _ = self._quality.pair_bad(index, valid_fraction=field.valid_fraction)
        m["bad_pair"] = float(pair_bad)
        # windows inside the gel: the mask of the earlier frame (the field's reference), sampled at the nodes
        ref_seg = self._prev_seg if self._prev_seg is not None else seg
        gx, gy = np.meshgrid(field.x, field.y)
        has_ref = ref_seg is not None and ref_seg.area_px > 0
        gel_nodes = _sample_mask(ref_seg, gx, gy) if has_ref else None
        core = _window_core(ref_seg, _window_px(field, self.piv_window_px)) if has_ref else None
        core_nodes = None if core is None else _sample_mask(ref_seg, gx, gy, core)
        in_gel = self._interior(gel_nodes, core_nodes, index, "nodes")
        if has_ref and seg is not None and seg.area_px > 0 and not frame_bad:
            self._check_followed(m, outline_motion(ref_seg, seg, field), field, index)

        m["hencky_areal"] = nanmean_or_nan(st.hencky_areal, in_gel)
        # the stall's field signal: the median step over the gel's stencil interior (the median is robust to the
        # edge windows, and a small gel keeps enough nodes for the detector's baseline)
        stall_nodes = _interior(gel_nodes, self.k)
        vals = st.hencky_areal[stall_nodes] if stall_nodes is not None and stall_nodes.shape == st.hencky_areal.shape \
            else np.ravel(st.hencky_areal)
        vals = vals[np.isfinite(vals)]
        stall_signal = float(np.median(vals)) if vals.size else nan
        m["hencky_paper"] = nanmean_or_nan(st.hencky_paper, in_gel)
        m["hencky_paper_cum"] = self._paper.add(m["hencky_paper"])
        lag_mask = None
        if has_ref and self._lag.shape is None:
            lag_mask = in_gel  # the first pair: the material points still sit on the field's nodes
        elif has_ref:
            lag_mask = self._interior(_sample_mask(ref_seg, self._lag.px, self._lag.py),
                                      _sample_mask(ref_seg, self._lag.px, self._lag.py, core), index,
                                      "material points")
        m["hencky_areal_cum"] = self._lag.add(field, st, point_mask=lag_mask)
        m["n_lost_points"] = float(self._lag.n_lost)
        m["valid_fraction"] = field.valid_fraction
        m["n_no_gradient"] = float(st.n_no_gradient)
        m["n_invalid_j"] = float(st.n_invalid_j)

        m["linear_contractility"] = nanmean_or_nan(st.exx + st.eyy, in_gel)
        noise_px, step_noise = self._noise(field, in_gel)
        m["piv_noise_px"] = self._noise_hist[-1] if self._noise_hist else nan
        if self.do_order:
            floor = self.anisotropy_floor
            if np.isfinite(noise_px) and min(field.shape) >= 2:
                floor = max(floor, noise_anisotropy_floor(noise_px, float(np.mean(field.spacing_px)), self.k,
                                                          n_sd=self.anisotropy_floor_noise_sd))
            o = strain_order(st.exx, st.eyy, st.exy, anisotropy_floor=floor, mask=in_gel)
            m.update(cos2theta=o.cos2theta, q_abs=o.q_abs, q_abs_noise_floor=o.noise_floor,
                     nematic_order=o.nematic_order, nematic_order_weighted=o.nematic_order_weighted,
                     nematic_order_noise_floor=o.noise_floor, n_directed=float(o.n_directed),
                     n_no_direction=float(o.n_no_direction), anisotropy_floor=floor)
        if self._corr is not None:
            m["kurtosis"] = self._intermittency(st, in_gel, lag_mask, index, step_noise, time_s)

        eps = self._lag.cum_field
        rate = self._lag.last_step / self.interval_s
        if self.stress_tensor:
            m["activity"], mo = self._tensor_stress(lag_mask, time_s)
        else:
            sig = stress(eps, rate, time_s, **self.stress_params)
            if lag_mask is not None:
                sig = np.where(lag_mask, sig, np.nan)
            m["activity"] = activity(sig)
            mo = moments(np.where(np.isfinite(sig), eps, np.nan), rate)

        if self._wall is not None:
            wall_events = self._wall.update(field.x, field.y, field.u, field.valid, seg, index=index, time_s=time_s,
                                            in_gel=gel_nodes, pair_bad=pair_bad, frame_bad=frame_bad)
            events += [e for e in wall_events if e.kind != "partial_slip" or "partial_slip" in self.events]
        shift = self._wall.shift_px if self._wall is not None else 0.0
        if seg is not None:
            if self.do_boundary:
                area = self._boundary_area(seg)
                m["boundary_hencky_cum"] = self._bnd.add(area if not frame_bad else float("nan"))
                m["boundary_hencky_paper_cum"] = self._bnd.cum_paper
                m["gel_area_um2"] = area * self.pixel_size_um**2
            if self._pathways is not None:
                events += self._pathways.update(seg, index=index, time_s=time_s, bad=frame_bad, shift_px=shift)
            if not frame_bad and seg.area_px > 0:
                self._prev_seg = seg

        hit = self._stall.update(index, time_s, stall_signal, bad=pair_bad)
        if hit is not None:
            self._phases.start_contraction()
            if self._emit_stall:
                events.append(self._stall_event(hit))
        self._stall_boundary.update(index, time_s, m["boundary_hencky_cum"], bad=frame_bad)
        phase = self._phases.update(m["hencky_areal"], bad=pair_bad)
        m["phase"] = float(phase) if self._emit_stall else nan

        m.update(stress_m_ee=mo.ee, stress_m_ed=mo.ed, stress_m_dd=mo.dd)
        for k, v in (("time_s", time_s), ("hencky_areal", m["hencky_areal"]),
                     ("hencky_areal_cum", m["hencky_areal_cum"]), ("boundary_hencky_cum", m["boundary_hencky_cum"]),
                     ("activity", m["activity"]), ("bad_pair", m["bad_pair"]),
                     ("m_ee", mo.ee), ("m_ed", mo.ed), ("m_dd", mo.dd)):
            self._series[k].append(float(v))
        events = [e if e.emitted_frame is not None else replace(e, emitted_frame=int(index)) for e in events]
        self._fired += events
        maps.update(
            exx=st.exx.astype(np.float32), eyy=st.eyy.astype(np.float32), exy=st.exy.astype(np.float32),
            hencky_areal=st.hencky_areal.astype(np.float32),
            hencky_areal_cum_field=eps.astype(np.float32),
        )
        return OnlineUpdate(metrics=m, maps=maps, events=events)

    def _stall_event(self, hit: tuple[int, float, float]) -> Event:
        i, t, conf = hit
        b = self._stall.baseline
        return Event("stall_end", int(i), float(t), conf,
                     f"field step strain left the pre-uncaging floor {b.mean:.2e} +- {self.stall_params['k_sd']:g} x "
                     f"{self._stall.sd:.1e} for {self.stall_params['m_frames']} good pairs")

    def _interior(self, mask: np.ndarray | None, core: np.ndarray | None, index: int, what: str) -> np.ndarray | None:
        """The points whose PIV window and fit stencil lie in the gel (`_interior` of ``core``).

        A gel smaller than a window plus a stencil has no such point: the stencil interior of the plain
        mask is used instead (edge windows included, strain under-read), with a warning the first time.
        """
        inner = _interior(core, self.k, fallback=False) if core is not None else None
        if inner is not None and inner.any():
            return inner
        if mask is not None and mask.any() and what not in self._shallow_warned:
            self._shallow_warned.add(what)
            log.warning("pair %d: no %s with its whole PIV window and %dx%d fit stencil inside the gel (the gel "
                        "is narrower than a window plus a stencil): the strain uses the gel's edge windows too and "
                        "under-reads; use smaller windows or a larger field of view", index, what, self.k, self.k)
        return _interior(mask, self.k)

    def _check_followed(self, m: dict[str, float], om, field: VectorField, index: int) -> None:
        """The pair's outline motion metrics; an unfollowed pair is counted and warned about (first time)."""
        reach = range_px(field, _window_px(field, self.piv_window_px))
        unfollowed = om.unfollowed(reach)
        m.update(outline_motion_px=om.moved_px, outline_unexplained_px=om.unexplained_px,
                 unfollowed_pair=float(unfollowed))
        if not unfollowed:
            return
        self._n_unfollowed += 1
        if self._n_unfollowed == 1:
            log.warning("pair %d: the gel's outline moved %.0f px (95th percentile) and the PIV field leaves %.0f px "
                        "of it unexplained, beyond the %.0f px its first window follows: this pair's strain is not "
                        "measured and every accumulated strain misses its step (metrics/unfollowed_pair, "
                        "n_unfollowed_pairs); take frames more often (docs/sim.md: the frame interval)",
                        index, om.moved_px, om.unexplained_px, reach)

    def _walls_now(self) -> tuple[float, float] | None:
        """The wall columns in the current frame: configured, moved by the drift the wall detector measured."""
        return self._wall.walls_now() if self._wall is not None else self.walls_px

    def _noise(self, field: VectorField, in_gel: np.ndarray | None) -> tuple[float, float]:
        """Running median PIV noise (px) inside the gel and the step Hencky noise SD it implies (NaN if unknown)."""
        valid = np.asarray(field.valid, bool) if in_gel is None else (np.asarray(field.valid, bool) & in_gel)
        est = piv_noise_px(field.u, field.v, valid) if min(field.shape) >= 3 else float("nan")
        if np.isfinite(est):
            self._noise_hist.append(est)
        elif self._noise_hist:
            self._noise_hist.append(self._noise_hist[-1])
        if not self._noise_hist:
            return float("nan"), float("nan")
        noise = float(np.median(self._noise_hist))
        return noise, hencky_step_noise_sd(noise, float(np.mean(field.spacing_px)), self.k)

    def _intermittency(self, st, in_gel: np.ndarray | None, lag_mask: np.ndarray | None, index: int,
                       step_noise: float, time_s: float) -> float:
        """Add this pair's field to the correlation history; the kurtosis of its causal row.

        The step strain noise is the larger of the one the PIV noise implies and the spatial SD of
        the step field measured before uncaging (``time_s < 0``: nothing moves but the noise), which
        includes what the residuals cannot see (errors shared by overlapping windows).
        """
        if time_s < 0 and np.isfinite(st.hencky_areal).any():
            vals = st.hencky_areal[in_gel] if in_gel is not None and in_gel.shape == st.hencky_areal.shape \
                else st.hencky_areal.ravel()
            if np.isfinite(vals).sum() >= 2:
                self._pre_sd.append(float(np.nanstd(vals)))
        if self._pre_sd:
            step_noise = max(step_noise, float(np.median(self._pre_sd))) if np.isfinite(step_noise) \
                else float(np.median(self._pre_sd))
        if self.intermittency_field == "accumulated":
            # at the first pair the material points still sit on the field's nodes: its gel windows are theirs
            mask = lag_mask if lag_mask is not None else in_gel
            fld, noise_sd = self._lag.cum_field, step_noise * math.sqrt(max(self._lag.n_steps, 1))
        else:
            fld, mask, noise_sd = st.hencky_areal, in_gel, step_noise
        if self._corr.n_added == 0 and self._corr.mask is None and mask is not None and fld.shape == mask.shape:
            self._corr.mask = np.asarray(mask, bool)  # the first pair's gel windows: one mask for every row
        if fld.size == 0:
            return float("nan")
        return self._corr.add(fld, frame=index, noise_sd=noise_sd, snr_min=self.intermittency_snr_min)

    def _tensor_stress(self, lag_mask: np.ndarray | None, time_s: float):
        """Activity ``<sigma:sigma>`` and moments of the tensor model on the accumulated Green-Lagrange tensor."""
        if self._lag.shape is None:
            return float("nan"), moments(np.zeros(0), np.zeros(0))
        eps = self._lag.green_lagrange()
        prev = self._eps_prev if self._eps_prev is not None else tuple(np.zeros_like(e) for e in eps)
        self._eps_prev = eps
        rate = tuple((e - p) / self.interval_s for e, p in zip(eps, prev, strict=True))
        if lag_mask is not None:
            eps = tuple(np.where(lag_mask, e, np.nan) for e in eps)
        return tensor_activity_and_moments(eps, rate, time_s, **self.stress_params)

    # ------------------------------------------------------------------ end of run
    def finish(self) -> list[Event]:
        """Events that need the whole run (called once at the end).

        Every event is detected live; this returns none beyond them (see `summary` for
        the whole-run numbers).
        """
        return []

    def series(self) -> dict[str, np.ndarray]:
        """Per-pair series kept for whole-run fits: time_s, hencky_areal_cum, activity and the stress moments."""
        return {k: np.asarray(v) for k, v in self._series.items()}

    def summary(self) -> dict[str, float]:
        """Whole-run numbers: stall and rise times, bad frames, activity decay rates around detachment, t_relax.

        ``stall_time_s`` is the field strain's stall (its per-pair step), ``stall_time_boundary_s`` the
        boundary strain's; each NaN with ``stall_reason_code`` / ``stall_boundary_reason_code``
        (`timing.STALL_REASON_CODES`: 0 found, 1 no pre-uncaging frames, 2 never left the baseline).
        The live detectors and `timing.stall_time` on `series` give the same numbers.
        """
        s = self.series()
        out: dict[str, float] = {"t_relax": t_relax(**self.stress_params)}
        stl, stb = self._stall.finish(), self._stall_boundary.finish()
        out.update(stall_time_s=stl.time_s, stall_reason_code=float(STALL_REASON_CODES[stl.reason]),
                   stall_time_boundary_s=stb.time_s,
                   stall_boundary_reason_code=float(STALL_REASON_CODES[stb.reason]))
        q = self._quality.counts
        out.update(n_bad_frames=float(q["bad_frames"]), n_bad_pairs=float(q["bad_pairs"]),
                   **{f"n_{k}": float(v) for k, v in q.items() if k.startswith("bad_") and k not in
                      ("bad_frames", "bad_pairs")}, n_quality_reference_resets=float(q["reference_resets"]),
                   n_unfollowed_pairs=float(self._n_unfollowed))
        if len(s["time_s"]) >= 2:
            i0 = max(stl.index, 0)
            rt = rise_time(s["time_s"], s["hencky_areal_cum"], start_index=i0)
            out.update(rise_time_s=rt.rise_time_s, t10_s=rt.t10_s, t90_s=rt.t90_s)
        det = [e for e in self._fired if e.kind == "detachment"]
        if det and len(s["time_s"]) >= 2:
            before, after = decay_rates_around(s["time_s"], s["activity"], det[0].time_s)
            out.update(decay_rate_before_per_s=before.rate_per_s, decay_rate_after_per_s=after.rate_per_s)
        if self._corr is not None:
            out["n_zero_variance_rows"] = float(self._corr.n_zero_variance)
            out["n_low_snr_rows"] = float(self._corr.n_low_snr)
            out["n_filled_entries"] = float(self._corr.n_filled)
            k_off, _ = self._corr.offline_kurtosis()
            out["kurtosis_offline_max"] = float(np.nanmax(k_off)) if np.isfinite(k_off).any() else float("nan")
        if self._noise_hist:
            out["piv_noise_px"] = float(np.median(self._noise_hist))
        return out

    def offline_arrays(self) -> dict[str, np.ndarray]:
        """Whole-run arrays for ``/offline`` in run.h5: the correlation matrix, its rows' kurtosis, the mask."""
        if self._corr is None or self._corr.n_added == 0:
            return {}
        C, frames = self._corr.matrix()
        k_off, _ = self._corr.offline_kurtosis()
        out = {"correlation_matrix": C.astype(np.float32), "correlation_frames": frames.astype(np.int64),
               "kurtosis_offline": np.asarray(k_off, np.float64)}
        if self._corr.mask is not None:
            out["correlation_mask"] = self._corr.mask.astype(np.uint8)
        return out

    def correlation(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Offline correlation matrix of the frames in the history and their frame indices (None if off)."""
        return None if self._corr is None else self._corr.matrix()


def _validate_k_jmin(k: int, j_min: float) -> None:
    from .gradients import _check

    _check(k, None)
    if not 0 < j_min < 1:
        raise bad_value("j_min", j_min, "use a value in (0, 1), e.g. 0.05")


def _interior(mask: np.ndarray | None, k: int, *, fallback: bool = True) -> np.ndarray | None:
    """Nodes whose whole k x k fit stencil lies in the gel (the frame edge does not erode).

    A stencil that reaches past the gel's edge fits a plane through vectors that do not
    move with the gel (replaced or background), which under-reads the strain: on the demo's
    finite gel the spatial mean read 9 % low with the edge nodes and 1-2 % without them.
    With ``fallback`` the mask itself is returned when nothing would be left.
    """
    if mask is None or k < 2:
        return mask
    inner = ndimage.binary_erosion(mask, structure=np.ones((k, k), bool), border_value=1)
    return inner if inner.any() or not fallback else mask


def _window_px(field: VectorField, configured: float | None = None) -> float:
    """The field's (last-pass) window size in px; else ``configured``; else the grid step."""
    w = field.settings.get("window_px") if field.settings else None
    if isinstance(w, (int, float)) and np.isfinite(w) and w > 0:
        return float(w)
    if configured is not None:
        return float(configured)
    sp = np.asarray(field.spacing_px, float)
    return float(np.max(sp[np.isfinite(sp)])) if np.isfinite(sp).any() else 0.0


def _window_core(seg: Segmentation, window_px: float) -> np.ndarray:
    """The gel eroded by half a PIV window: points whose whole window lies in the gel (the frame edge does not erode).

    A window that straddles the gel's edge reads the displacement of its material part only
    (biased toward the gel's inside), which carries into the strain of every stencil that uses it:
    on the 32x32 lattice runs the mean accumulated strain read 9 % low with those nodes, 2 % without.
    """
    half = math.ceil(window_px / (2 * seg.factor) - 1e-6)
    if half < 1:
        return np.asarray(seg.mask, bool)
    return ndimage.minimum_filter(seg.mask.astype(np.uint8), size=2 * half + 1, mode="constant", cval=1) > 0


def _sample_mask(seg: Segmentation, px: np.ndarray, py: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """The segmentation mask (or ``mask`` on its working grid) at frame-px positions (nearest; False outside)."""
    f = seg.factor
    grid = seg.mask if mask is None else mask
    r = np.floor(np.asarray(py) / f).astype(np.intp)
    c = np.floor(np.asarray(px) / f).astype(np.intp)
    h, w = grid.shape
    ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    out = np.zeros(np.shape(px), bool)
    out[ok] = grid[r[ok], c[ok]]
    return out
