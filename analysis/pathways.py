"""Stress-relaxation pathways, frame by frame: detachment from the flow and the masks, the others from the masks.

Detachment (`WallDetachmentDetector`): the gel's normal motion at the walls, relative
to the stage drift, and the gel edge's distance to each wall in the masks.

From each `Segmentation` (the gel between the walls), `PathwayDetector`:

- hourglass: the mid-gel height (rows covered in the middle column between the
  walls) shrinks below ``neck_ratio`` of its baseline and below ``neck_ratio`` of
  the heights near both walls, while both walls hold;
- local rupture: a new hole larger than ``min_hole_frac`` of the gel opens inside it;
- global rupture: the gel is in two or more pieces larger than ``min_piece_frac`` of
  its baseline area.

The gel is followed from frame to frame: its pieces are the components that overlap
(by at least half their area) the gel of the previous good frame, grown by
``wall_tol_px``, starting from the baseline's largest component. Debris, a second
object or unseeded texture already separate from the gel at the start is never
counted as a piece of it, and holes already open at the start (followed the same
way) are not new: a scene that looks the same all along fires nothing.

Each must hold for ``m_frames`` consecutive good frames, fires once, at the first
frame of the run, with `events.confidence_from_margin` of its margin over the
threshold. The geometric baseline is the first ``baseline_frames`` good frames
with a gel. A bad frame (flash, defocus) or one without a segmented gel is no
evidence: it is skipped, neither extending nor breaking a run.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from gelstream.errors import bad_value

from .events import Event, confidence_from_margin
from .segmentation import Segmentation

MASK_EVENTS = ("hourglass", "local_rupture", "global_rupture")
WALL_EVENTS = ("detachment", "hourglass", "partial_slip")
NOISE_PAIRS = 50
"""Latest quiet good pairs whose successive span differences give the span's noise."""
NOISE_MIN_PAIRS = 6
"""Quiet good pairs needed before the span's noise is read from their differences."""
NOISE_TRUST_PAIRS = 15
"""Quiet good pairs from which on the differences alone give the noise (before: also the windows' scatter)."""
MAX_HISTORY = 10_000
"""Good pairs `WallDetachmentDetector` remembers (for the mask path's onset and a late t = 0)."""


def wall_contact(mask: np.ndarray, col: int, *, tol: int) -> float:
    """Fraction of the mask's rows whose gel reaches within ``tol`` columns of column ``col``."""
    rows = mask.any(axis=1)
    n = int(rows.sum())
    if n == 0:
        return 0.0
    lo, hi = max(col - tol, 0), min(col + tol + 1, mask.shape[1])
    if hi <= lo:
        return 0.0
    return float(mask[:, lo:hi].any(axis=1).sum()) / n


def _grown(mask: np.ndarray, px: int) -> np.ndarray:
    """``mask`` dilated by a (2 px + 1)-square."""
    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)


def _components(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4-connected components of ``mask``: the label image (0 = background) and each component's size, px."""
    _, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=4)
    return lab, stats[1:, cv2.CC_STAT_AREA]


def _overlapping(lab: np.ndarray, sizes: np.ndarray, region: np.ndarray) -> np.ndarray:
    """For each labelled component (sizes ``sizes``), whether at least half of it lies in ``region``."""
    inside = np.bincount(lab[region], minlength=len(sizes) + 1)[1:]
    return inside * 2 >= sizes


def column_height(mask: np.ndarray, col: int, *, half_width: int = 1) -> float:
    """Rows covered by the mask around column ``col`` (mean over ``2*half_width+1`` columns)."""
    lo, hi = max(col - half_width, 0), min(col + half_width + 1, mask.shape[1])
    if hi <= lo:
        return 0.0
    return float(mask[:, lo:hi].sum(axis=0).mean())


class PathwayDetector:
    """Live detectors of hourglass, local and global rupture (detachment: `WallDetachmentDetector`).

    Parameters
    ----------
    enabled : sequence of str
        Which of `MASK_EVENTS` to run (wall events need ``walls_px``).
    walls_px : (float, float), optional
        Wall columns in frame px (pinned scenes).
    m_frames : int
        Consecutive frames a condition must hold.
    baseline_frames : int
        Frames with a gel that set the baselines.
    """

    def __init__(self, *, enabled: tuple[str, ...], walls_px: tuple[float, float] | None = None,
                 m_frames: int = 2, baseline_frames: int = 3, wall_tol_px: float = 12.0,
                 contact_drop: float = 0.5, neck_ratio: float = 0.9, min_hole_frac: float = 0.01,
                 min_piece_frac: float = 0.1) -> None:
        bad = [e for e in enabled if e not in MASK_EVENTS]
        if bad:
            raise bad_value("events", bad, f"choose mask events from {MASK_EVENTS}")
        if walls_px is None and any(e in WALL_EVENTS for e in enabled):
            raise bad_value("walls_px", None, "give wall columns for hourglass, or run a free scene")
        self.enabled = tuple(enabled)
        self.walls_px = walls_px
        self.m_frames, self.baseline_frames = int(m_frames), int(baseline_frames)
        self.wall_tol_px, self.contact_drop, self.neck_ratio = wall_tol_px, contact_drop, neck_ratio
        self.min_hole_frac, self.min_piece_frac = min_hole_frac, min_piece_frac
        self._base: list[dict[str, float]] = []
        self.baseline: dict[str, float] | None = None
        self._runs: dict[str, list[tuple[int, float, float]]] = {e: [] for e in self.enabled}
        self.fired: dict[str, Event] = {}
        self._gel: np.ndarray | None = None  # the followed gel's pieces in the last good frame (working px)
        self._old_holes: np.ndarray | None = None  # holes open since the baseline, followed
        self._pieces: list[float] = []  # this frame's pieces of the followed gel, px (largest first)
        self._new_hole_px = 0.0  # this frame's largest hole not open at the baseline, px

    def _features(self, seg: Segmentation, shift_px: float = 0.0) -> dict[str, float]:
        f = seg.factor
        mask = seg.pieces if seg.pieces is not None else seg.mask
        feats = {"area": seg.area_px}
        if self.walls_px is not None:
            lw, rw = (round((w + shift_px) / f) for w in self.walls_px)
            tol = max(1, round(self.wall_tol_px / f))
            feats["contact_l"] = wall_contact(mask, lw, tol=tol)
            feats["contact_r"] = wall_contact(mask, rw, tol=tol)
            span = rw - lw
            feats["h_mid"] = column_height(mask, lw + span // 2)
            feats["h_l"] = column_height(mask, lw + max(tol, span // 8))
            feats["h_r"] = column_height(mask, rw - max(tol, span // 8))
        return feats

    def _condition(self, kind: str, seg: Segmentation, ft: dict[str, float]) -> float | None:
        """Margin (>= 0) if the condition holds, else None."""
        b = self.baseline
        if kind == "hourglass":
            holds = all(ft[c] >= self.contact_drop * b[c] for c in ("contact_l", "contact_r"))
            one_piece = sum(a >= self.min_piece_frac * b["area"] for a in self._pieces) == 1
            if not holds or not one_piece or b["h_mid"] <= 0 or ft["h_mid"] <= 0:
                return None
            r_base = ft["h_mid"] / b["h_mid"]
            r_sides = ft["h_mid"] / max(min(ft["h_l"], ft["h_r"]), 1e-9)
            r = max(r_base, r_sides)
            return (1 - r) / (1 - self.neck_ratio) if r <= self.neck_ratio else None
        if kind == "local_rupture":
            if seg.area_px <= 0:
                return None
            frac = self._new_hole_px / seg.area_px
            return frac / self.min_hole_frac if frac >= self.min_hole_frac else None
        # global rupture: the followed gel's second-largest piece over the piece threshold
        big = [a for a in self._pieces if a >= self.min_piece_frac * b["area"]]
        return big[1] / (self.min_piece_frac * b["area"]) if len(big) >= 2 else None

    def _follow(self, seg: Segmentation) -> None:
        """Update the followed gel's pieces and the holes open since the baseline from this frame."""
        grow = max(1, round(self.wall_tol_px / seg.factor))
        area = seg.factor**2
        if len(seg.component_areas_px) <= 1:  # one component: it is the gel
            self._gel, self._pieces = seg.mask, [seg.area_px]
        else:
            mask = seg.pieces if seg.pieces is not None else seg.mask
            lab, sizes = _components(mask)
            if self._gel is None or self._gel.shape != mask.shape:
                self._gel = seg.mask
            kept = _overlapping(lab, sizes, _grown(self._gel, grow))
            if kept.any():
                self._gel = np.concatenate(([False], kept))[lab]
            self._pieces = sorted((float(a) * area for a in sizes[kept]), reverse=True)
        if "local_rupture" not in self.enabled:
            return
        holes = seg.mask & ~seg.raw
        if self._old_holes is None or self._old_holes.shape != holes.shape:
            self._old_holes = np.zeros(holes.shape, bool)
        if not holes.any():
            self._old_holes[:] = False
            self._new_hole_px = 0.0
            return
        hl, hs = _components(holes)
        if self.baseline is None:
            old = np.ones(len(hs), bool)  # every hole of a baseline frame is there from the start
        elif self._old_holes.any():
            old = _overlapping(hl, hs, _grown(self._old_holes, grow))
        else:
            old = np.zeros(len(hs), bool)
        self._old_holes = np.concatenate(([False], old))[hl]
        self._new_hole_px = float(hs[~old].max()) * area if (~old).any() else 0.0

    def update(self, seg: Segmentation, *, index: int, time_s: float, bad: bool = False,
               shift_px: float = 0.0) -> list[Event]:
        """Feed one frame's segmentation; return the events that fire at it.

        ``bad``: the frame is no evidence (skipped); ``shift_px``: the walls' drift since the start, px.
        """
        if bad or seg.area_px <= 0:
            return []
        self._follow(seg)
        if self.baseline is None:
            self._base.append(self._features(seg, shift_px))
            if len(self._base) >= self.baseline_frames:
                self.baseline = {k: float(np.median([d[k] for d in self._base])) for k in self._base[0]}
            return []
        ft = self._features(seg, shift_px)
        out: list[Event] = []
        for kind in self.enabled:
            if kind in self.fired:
                continue
            margin = self._condition(kind, seg, ft)
            run = self._runs[kind]
            if margin is None:
                run.clear()
                continue
            run.append((index, time_s, margin))
            if len(run) >= self.m_frames:
                i, t, _ = run[0]
                m = min(r[2] for r in run)
                ev = Event(kind, int(i), float(t), confidence_from_margin(m),
                           f"{kind} held {self.m_frames} frames, {m:.2f}x its threshold")
                self.fired[kind] = ev
                out.append(ev)
        return out


@dataclass
class WallFlow:
    """The flow next to the walls in one pair (px per frame, +u along columns).

    ``u_left``/``u_right``: median normal displacement of the gel's windows next to each
    wall; ``se_left``/``se_right`` their standard errors (1.4826 MAD / sqrt(n)); ``span``:
    ``u_left - u_right``, the shrinking of the wall-to-wall span (drift-free);
    ``n_left``/``n_right``: windows used.
    """

    u_left: float
    u_right: float
    se_left: float
    se_right: float
    n_left: int
    n_right: int

    @property
    def span(self) -> float:
        return self.u_left - self.u_right

    @property
    def span_se(self) -> float:
        return float(np.hypot(self.se_left, self.se_right))

    @property
    def weight(self) -> float:
        """``1/n_left + 1/n_right``: the span's noise variance in units of one window's (NaN without windows)."""
        if self.n_left < 1 or self.n_right < 1:
            return float("nan")
        return 1.0 / self.n_left + 1.0 / self.n_right


def wall_flow(x: np.ndarray, y: np.ndarray, u: np.ndarray, valid: np.ndarray | None, walls_px: tuple[float, float],
              *, in_gel: np.ndarray | None = None, band_spacings: float = 2.0,
              inset_spacings: float = 1.0) -> WallFlow:
    """Normal flow next to each wall: grid columns ``inset_spacings`` to ``inset + band_spacings`` spacings inside.

    Parameters
    ----------
    x, y : numpy.ndarray
        Grid centres, px (1-D).
    u : numpy.ndarray
        Displacement along columns, ``(len(y), len(x))``.
    valid : numpy.ndarray of bool, optional
        PIV validity per node (invalid nodes are not used).
    walls_px : (float, float)
        Wall columns in this frame (drift included).
    in_gel : numpy.ndarray of bool, optional
        Nodes inside the gel (the earlier frame's mask): only they are used. The nodes on the gel's
        top and bottom rows are left out (a window on a corner, where the edge along the wall moves,
        reads a mirror-symmetric bias in ``u`` at the two walls) when that leaves 2 nodes in a band.
    """
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    dx = float(np.median(np.diff(x))) if len(x) > 1 else 16.0
    ok = np.isfinite(u)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    gel = eroded = None
    if in_gel is not None:
        gel = np.asarray(in_gel, bool)
        eroded = ndimage.binary_erosion(gel, structure=np.ones((3, 1), bool), border_value=1)
    out = []
    for side, w in zip((1.0, -1.0), walls_px, strict=True):
        d = side * (x - w)  # distance into the gel
        # from one spacing inside (a window on the wall is half background, which reads a biased u under
        # drift) to ``band_spacings`` more
        cols = (d >= inset_spacings * dx) & (d <= (inset_spacings + band_spacings) * dx)
        sel = ok & cols[None, :]
        if gel is not None:
            # the gel's windows off its top and bottom rows; on a gel only a few rows high, its windows; never
            # the background's (a dark, textureless background reads garbage or the stage's zero)
            sel = sel & eroded if (sel & eroded).sum() >= 2 else sel & gel
        vals = u[sel]
        if vals.size == 0:
            out.append((float("nan"), float("nan"), 0))
            continue
        med = float(np.median(vals))
        # the noise from the scatter about each column's median (a gel contracting towards a wall has a
        # gradient across the band: that is signal, not noise)
        # (a column with one window has no scatter to give: its zero residual would read the noise low)
        resid = [u[sel[:, j], j] - np.median(u[sel[:, j], j]) for j in np.flatnonzero(sel.sum(0) >= 2)]
        se = (1.4826 * float(np.median(np.abs(np.concatenate(resid)))) / np.sqrt(vals.size) if resid
              else float("nan"))
        out.append((med, se, int(vals.size)))
    (ul, sl, nl), (ur, sr, nr) = out
    return WallFlow(ul, ur, sl, sr, nl, nr)


def edge_gaps(seg: Segmentation, walls_px: tuple[float, float]) -> tuple[float, float]:
    """Median distance, frame px, from each wall to the gel edge over the mask's rows (+ = gel away from the wall)."""
    m = seg.mask
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return float("nan"), float("nan")
    f = seg.factor
    sub = m[rows]
    first = np.argmax(sub, axis=1)
    last = sub.shape[1] - 1 - np.argmax(sub[:, ::-1], axis=1)
    left_edge = float(np.median(first)) * f
    right_edge = (float(np.median(last)) + 1.0) * f - 1.0
    return left_edge - walls_px[0], walls_px[1] - right_edge


@dataclass(frozen=True)
class PartialSlip:
    """A significant slip at the walls that stopped while the gel held on (a wall node or a few letting go).

    ``frame``/``time_s``: its first moving pair; ``end_frame``: its last; ``slip_px``: the span's shrinking
    over its pairs (px); ``slip_left_px``/``slip_right_px``: each wall's share (normal motion relative to the
    drift, + = off its wall); ``peak_z``: its largest pair in noise SDs.
    """

    frame: int
    time_s: float
    end_frame: int
    slip_px: float
    slip_left_px: float
    slip_right_px: float
    peak_z: float


class WallDetachmentDetector:
    """Live detachment from the walls: the gel's normal motion at a wall, and its edge in the masks.

    Flow evidence, per good pair: the wall-to-wall span shrinks, ``span = u_left - u_right``
    (median normal displacement of the gel windows next to each wall, `wall_flow`). A stage
    drift moves both walls' windows alike and cancels in ``span``; motion along a wall (v)
    never enters. A pinned gel's span is zero plus PIV noise; a detaching gel's span is the
    rate at which its edges leave the walls, which may build up over a few frames. The
    evidence is accumulated by a one-sided CUSUM of the span in units of its noise,
    ``z = span / sd``::

        S_i = max(0, S_{i-1} + z_i - k),   k = max(k_ref, min_speed_px / sd)   (good pairs after uncaging)

    and the detachment fires when ``S >= h`` (``k_ref`` and ``h`` in noise SDs): a strong onset
    (``z >= h + k``) at its first pair, a slower one after the few pairs whose excess adds up
    to ``h``, a gradual one when its speed has built up. The reference ``k`` is at least
    ``min_speed_px``, the slowest span rate that counts as detachment, so that a small constant
    PIV bias never adds up. ``sd``, the span's noise, is read from the data: the SD (from the
    mean absolute deviation) of the successive differences of the quiet good pairs (the
    pre-uncaging pairs and those of excursions that died out; at least `NOISE_MIN_PAIRS`) and
    of the quiet spans about zero (PIV errors correlated from pair to pair, which differences
    cancel), and while there are fewer than `NOISE_TRUST_PAIRS`, at least ``se_factor`` times the median
    per-pair standard error (from the scatter of the windows; neighbouring windows overlap, so
    the true scatter of the span is about twice the naive standard error), never below
    ``sd_floor_px``. ``frame`` is the change point within the excursion (the pairs since ``S``
    last was 0): the start that maximises ``(sum z)^2 / n`` over the pairs from it on.

    Which wall let go: each wall's normal motion relative to the drift, ``u_left - drift`` and
    ``drift - u_right``, where the drift is the running median of ``(u_left + u_right) / 2``
    over the last ``drift_window`` quiet good pairs (both walls hold: their windows move with the
    stage only; frozen during an excursion and after the detachment). A wall is named when its
    mean relative motion over the pairs from the change point on is at least ``wall_share`` of the span.

    Mask evidence, per good frame: the gel edge's median distance to each wall (walls shifted
    by the accumulated drift) has grown by more than ``mask_tol_px`` over its reference (the
    median over pre-uncaging frames, else the first good frame) for ``m_frames`` frames.

    Bad pairs/frames (flash, defocus, empty) are skipped: they neither add to nor reset the
    evidence. Fires once. Confidence: `events.confidence_from_margin` of ``S / h`` at the
    firing pair (calibrated in docs/detection.md).
    """

    def __init__(self, *, walls_px: tuple[float, float], m_frames: int = 2, k_ref: float = 1.0, h: float = 6.0,
                 min_speed_px: float = 0.08, sd_floor_px: float = 0.015, se_factor: float = 2.5,
                 band_spacings: float = 2.0, mask_tol_px: float = 6.0, drift_window: int = 8,
                 wall_share: float = 0.3, persist_ratio: float = 0.5, persist_s: float = 1.0,
                 detach_slip_px: float = 6.0) -> None:
        if m_frames < 1:
            raise bad_value("m_frames", m_frames, "use at least 1 frame")
        if not sd_floor_px > 0:
            raise bad_value("sd_floor_px", sd_floor_px, "use a positive noise floor, px per frame")
        if not h > 0 or not k_ref >= 0:
            raise bad_value("h, k_ref", (h, k_ref), "use a positive CUSUM threshold h and a reference k_ref >= 0")
        self.walls_px = (float(walls_px[0]), float(walls_px[1]))
        self.m_frames, self.k_ref, self.h = int(m_frames), float(k_ref), float(h)
        self.min_speed_px = float(min_speed_px)
        self.sd_floor_px, self.se_factor = float(sd_floor_px), float(se_factor)
        self.band_spacings, self.mask_tol_px = float(band_spacings), float(mask_tol_px)
        self.drift_window, self.wall_share = int(drift_window), float(wall_share)
        if not 0 < persist_ratio <= 1:
            raise bad_value("persist_ratio", persist_ratio, "use a fraction in (0, 1] of the previous pair's slip")
        if not persist_s >= 0 or not detach_slip_px > 0:
            raise bad_value("persist_s, detach_slip_px", (persist_s, detach_slip_px),
                            "use a duration >= 0 s and a slip > 0 px")
        self.persist_ratio, self.persist_s, self.detach_slip_px = float(persist_ratio), float(persist_s), \
            float(detach_slip_px)
        self._pair_s = float("inf")  # the frame interval, s (from the good pairs' times; unknown: any run lasts)
        self._last_t: float | None = None
        self.partial_slips: list[PartialSlip] = []
        self._significant = False  # the current excursion has reached S >= h (a slip; is it going on?)
        self._peak_cusum = 0.0
        self._spans: list[float] = []  # good pairs' spans outside any excursion (their noise, from differences)
        self._ses: list[float] = []
        self._weights: list[float] = []  # the quiet pairs' `WallFlow.weight`
        self._pre_gaps: list[tuple[float, float]] = []
        self._gap_ref: tuple[float, float] | None = None
        self._drifts: list[float] = []
        self.drift_px = 0.0  # current drift rate, px per frame (along x)
        self.shift_px = 0.0  # accumulated drift, px
        self.cusum = 0.0
        self._excursion: list[tuple[int, float, float, WallFlow, float]] = []  # (index, time, z, flow, k) since S > 0
        self._mask_run: list[tuple[int, float, float, str]] = []
        self._history: list[tuple[int, float, float, float]] = []  # (index, time, z, span) of good pairs
        self.fired: Event | None = None
        self.last: dict[str, float] = {}

    def set_baseline_end(self, frame: int) -> None:
        """t = 0 was found from the data at ``frame``: the pairs before it are baseline (noise), not evidence."""
        run, self._excursion, self.cusum = self._excursion, [], 0.0
        for r in run:
            if r[0] < frame:
                self._quiet(r[3])
                continue
            self.cusum = max(0.0, self.cusum + r[2] - r[4])
            self._excursion = [*self._excursion, r] if self.cusum > 0 else []
        self._significant = self.cusum >= self.h

    def _quiet(self, flow: WallFlow) -> None:
        """A pair without evidence: it measures the span's noise (per window, see `noise_sd`) and the drift."""
        root = float(np.sqrt(flow.weight))
        self._spans.append(flow.span / root)
        del self._spans[:-NOISE_PAIRS]
        self._weights.append(flow.weight)
        del self._weights[:-NOISE_PAIRS]
        if np.isfinite(flow.span_se):
            self._ses.append(flow.span_se / root)
            del self._ses[:-NOISE_PAIRS]
        self._drifts.append(0.5 * (flow.u_left + flow.u_right))
        self._drifts = self._drifts[-self.drift_window:]
        self.drift_px = float(np.median(self._drifts))

    def walls_now(self) -> tuple[float, float]:
        """The wall columns in the current frame (configured + accumulated drift)."""
        return self.walls_px[0] + self.shift_px, self.walls_px[1] + self.shift_px

    def noise_sd(self, flow: WallFlow | None = None) -> float:
        """The span's noise SD, px per frame, of the pair ``flow`` (default: a pair of the median weight so far).

        The noise is measured per window (each quiet span divided by ``sqrt(flow.weight)``) and scaled
        back by the pair's own ``sqrt(weight)``: a span resting on fewer valid windows (a PIV that
        degrades as the gel bleaches or loses texture) is noisier, and reads fewer SDs. ``flow``'s own
        standard error also counts while the noise is not yet known from enough quiet pairs (the first
        good pair of a run without pre-uncaging frames has no other).
        """
        weight = flow.weight if flow is not None else float("nan")
        if not np.isfinite(weight):
            weight = float(np.median(self._weights)) if self._weights else float("nan")
        unit = self._unit_sd(flow)
        return max(self.sd_floor_px, unit * float(np.sqrt(weight))) if np.isfinite(weight) and unit > 0 \
            else self.sd_floor_px

    def _unit_sd(self, flow: WallFlow | None) -> float:
        """The noise SD of one window's normal displacement, px per frame (0 when nothing measures it yet)."""
        terms = [0.0]
        if len(self._spans) >= NOISE_MIN_PAIRS:
            d = np.diff(self._spans[-NOISE_PAIRS:])
            # mean absolute deviation (x 1.2533 = SD for Gaussian noise): efficient on the few pairs of an
            # early detachment, and an outlier makes it larger, never smaller
            terms.append(1.2533 * float(np.mean(np.abs(d - np.median(d)))) / np.sqrt(2.0))
            # and the spans' own scatter about zero (a holding gel's span is zero): PIV errors are correlated
            # from pair to pair when the same texture sits in a window for many pairs (slow motion, drift),
            # which the differences cancel and a CUSUM would add up
            terms.append(1.2533 * float(np.mean(np.abs(self._spans[-NOISE_PAIRS:]))))
        own = flow is not None and np.isfinite(flow.span_se) and np.isfinite(flow.weight)
        ses = [*self._ses, flow.span_se / float(np.sqrt(flow.weight))] if own else self._ses
        if len(self._spans) < NOISE_TRUST_PAIRS and ses:
            terms.append(self.se_factor * float(np.median(ses)))
        return max(terms)

    def update(self, x: np.ndarray, y: np.ndarray, u: np.ndarray, valid: np.ndarray | None,
               seg: Segmentation | None, *, index: int, time_s: float, in_gel: np.ndarray | None = None,
               pair_bad: bool = False, frame_bad: bool = False) -> list[Event]:
        """Feed one pair (its field and the later frame's segmentation); return the detachment once.

        ``pair_bad``: the pair is no flow evidence; ``frame_bad``: the later frame is no mask evidence.
        """
        walls = self.walls_now()
        flow = wall_flow(x, y, u, valid, walls, in_gel=in_gel, band_spacings=self.band_spacings)
        pre = time_s < 0
        good_flow = not pair_bad and np.isfinite(flow.span)
        z = float("nan")
        out: list[Event] = []
        if good_flow:
            sd = self.noise_sd(flow)
            z = flow.span / sd
            k = max(self.k_ref, self.min_speed_px / sd)
            self._history.append((index, time_s, z, flow.span))
            if self._last_t is not None and time_s > self._last_t:
                self._pair_s = min(self._pair_s, time_s - self._last_t) if np.isfinite(self._pair_s) \
                    else time_s - self._last_t
            self._last_t = time_s
            del self._history[:-MAX_HISTORY]
            if pre:
                self._quiet(flow)
            elif self.fired is None:
                self.cusum = max(0.0, self.cusum + z - k)
                if self.cusum > 0 or self._significant:
                    self._excursion.append((index, time_s, z, flow, k))
                else:  # the excursion died out: it was noise
                    for r in self._excursion:
                        self._quiet(r[3])
                    self._quiet(flow)
                    self._excursion = []
                # a significant slip (S >= h) is a detachment only once it is seen to go on
                self._significant = self._significant or self.cusum >= self.h
                self._peak_cusum = max(self._peak_cusum, self.cusum) if self._significant else 0.0
                if self._significant:
                    verdict = self._slip_verdict()
                    if verdict == "detachment":
                        out.append(self._fire_flow())
                    elif verdict == "partial":
                        out.append(self._end_partial_slip())
        self.shift_px += self.drift_px  # the stage moves on during bad pairs too
        self.last = {"span_px": flow.span, "u_left_px": flow.u_left, "u_right_px": flow.u_right,
                     "drift_px": self.drift_px, "z": z, "cusum": self.cusum}
        grow = self._gap_growth(seg, pre=pre) if seg is not None and seg.area_px > 0 and not frame_bad else None
        self.last["gap_growth_left_px"], self.last["gap_growth_right_px"] = grow or (float("nan"), float("nan"))
        if self.fired is not None or grow is None:
            return out
        worst = int(np.nanargmax(grow)) if np.isfinite(grow).any() else -1
        if worst >= 0 and grow[worst] > self.mask_tol_px:
            walls_out = [n for n, g in zip(("left", "right"), grow, strict=True) if g > self.mask_tol_px]
            self._mask_run.append((index, time_s, grow[worst] / self.mask_tol_px, "+".join(walls_out)))
        else:
            self._mask_run = []
        if len(self._mask_run) >= self.m_frames:
            out.append(self._fire_mask())
        return out

    def _gap_growth(self, seg: Segmentation, *, pre: bool) -> tuple[float, float] | None:
        """How much further from each wall the gel edge is than at the start, px (None before uncaging)."""
        gl, gr = edge_gaps(seg, self.walls_now())
        if pre:
            self._pre_gaps.append((gl, gr))
            return None
        if self._gap_ref is None:
            self._gap_ref = ((float(np.nanmedian([g[0] for g in self._pre_gaps])),
                              float(np.nanmedian([g[1] for g in self._pre_gaps])))
                             if self._pre_gaps else (gl, gr))
        return gl - self._gap_ref[0], gr - self._gap_ref[1]

    def _slip_verdict(self) -> str:
        """Whether the significant slip of the excursion goes on (detachment), has stopped (partial) or is undecided.

        A wall node (or a few) letting go while the rest of the wall holds gives a bounded recoil: the
        gel's edge slips for about its relaxation time, each pair a fraction of the one before, then stops
        (a pair with ``z <= k``): a partial slip. A gel that leaves its wall keeps moving: the trailing run
        of moving pairs (``z > k``) lasts at least ``persist_s`` seconds (at frames that far apart or more,
        one pair: the recoil fits in it), and neither of its last two pairs fell below ``persist_ratio``
        of the largest pair up to it (steady or speeding up); or the excursion's slip adds up to ``detach_slip_px`` (the
        edge has moved as far as the masks' tolerance), however short.
        """
        run = self._excursion
        last = run[-1]
        if last[2] <= last[4]:
            return "partial"
        moving = []
        for r in reversed(run):
            if r[2] <= r[4]:
                break
            moving.append(r)
        moving.reverse()
        if sum(r[3].span for r in run if r[2] > r[4]) >= self.detach_slip_px:
            return "detachment"
        lasted = len(moving) * self._pair_s >= self.persist_s
        spans = np.array([r[3].span for r in moving])
        # neither of the last two pairs fell below persist_ratio of the largest pair up to it
        steady = bool(np.all(spans[-2:] >= self.persist_ratio * np.maximum.accumulate(spans)[-2:]))
        if lasted and steady:
            return "detachment"
        return "pending"

    def _end_partial_slip(self) -> Event:
        """Record the excursion as a partial slip, start the evidence again from zero; the ``partial_slip`` event."""
        run = [r for r in self._excursion if r[2] > r[4]]
        flows = [r[3] for r in run]
        slip_l = float(sum(f.u_left - self.drift_px for f in flows))
        slip_r = float(sum(self.drift_px - f.u_right for f in flows))
        self.partial_slips.append(PartialSlip(frame=int(run[0][0]), time_s=float(run[0][1]), end_frame=int(run[-1][0]),
                                              slip_px=float(sum(f.span for f in flows)), slip_left_px=slip_l,
                                              slip_right_px=slip_r, peak_z=float(max(r[2] for r in run))))
        p = self.partial_slips[-1]
        margin = max(self._peak_cusum, self.cusum) / self.h
        wall = ("both" if min(slip_l, slip_r) >= self.wall_share * p.slip_px
                else "left" if slip_l > slip_r else "right")
        detail = (f"wall={wall}: the span shrank {p.slip_px:.3f} px over {len(run)} pair(s) (frames {p.frame}-"
                  f"{p.end_frame}; left {slip_l:+.3f}, right {slip_r:+.3f} px off the walls), up to {p.peak_z:.0f} "
                  f"noise SDs, then stopped: the gel holds (partial slip {len(self.partial_slips)})")
        self.cusum, self._excursion, self._significant, self._peak_cusum = 0.0, [], False, 0.0
        return Event("partial_slip", p.frame, p.time_s, confidence_from_margin(margin), detail)

    def _change_point(self) -> int:
        """The start that maximises the likelihood ratio of a mean shift, (sum z)^2 / n, over the excursion."""
        zs = np.array([r[2] for r in self._excursion])
        tail = np.cumsum(zs[::-1])[::-1]
        return int(np.argmax(np.where(tail > 0, tail**2, 0.0) / np.arange(len(zs), 0, -1)))

    def _fire_flow(self) -> Event:
        run = self._excursion
        start = self._change_point()
        i, t = run[start][0], run[start][1]
        flows = [r[3] for r in run[start:]]
        span = float(np.mean([f.span for f in flows]))
        rel_l = float(np.mean([f.u_left for f in flows])) - self.drift_px
        rel_r = self.drift_px - float(np.mean([f.u_right for f in flows]))
        named = [n for n, a in (("left", rel_l), ("right", rel_r)) if a >= self.wall_share * span]
        wall = "both" if len(named) != 1 else named[0]
        margin = self.cusum / self.h
        detail = (f"wall={wall}: span shrinking {span:.3f} px/frame over {len(flows)} pair(s), CUSUM "
                  f"{self.cusum:.1f} noise SDs ({margin:.1f}x threshold {self.h:g}, SD {self.noise_sd():.3f} px); "
                  f"normal motion left {rel_l:+.3f}, right {rel_r:+.3f} px/frame relative to drift "
                  f"{self.drift_px:+.3f}")
        if self.partial_slips:
            first = self.partial_slips[0]
            n = len(self.partial_slips)
            detail += f"; after {n} partial slip(s), first at {first.frame} ({first.slip_px:.2f} px)"
        self.fired = Event("detachment", int(i), float(t), confidence_from_margin(margin), detail)
        return self.fired

    def _fire_mask(self) -> Event:
        i, t = self._mask_run[0][0], self._mask_run[0][1]
        # back to the start of the flow excess (over 2 SDs and min_speed_px) that led up to it
        for j, tj, z, span in reversed(self._history):
            if j >= i:
                continue
            if not (z >= 2.0 and span >= self.min_speed_px):
                break
            i, t = j, tj
        margin = min(r[2] for r in self._mask_run)
        wall = self._mask_run[-1][3] if self._mask_run[-1][3] in ("left", "right") else "both"
        detail = (f"wall={wall}: gel edge {margin * self.mask_tol_px:.1f} px further from the wall than at the "
                  f"start, for {self.m_frames} frames (masks)")
        self.fired = Event("detachment", int(i), float(t), confidence_from_margin(margin), detail)
        return self.fired
