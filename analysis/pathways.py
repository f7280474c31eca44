"""Stress-relaxation pathways, frame by frame: detachment from the flow and the masks, the others from the masks.

Detachment (`WallDetachmentDetector`): the gel's normal motion at the walls, relative
to the stage drift, and the gel edge's distance to each wall in the masks.

From each `Segmentation` (the gel between the walls), `PathwayDetector`:

- hourglass: the mid-gel height (rows covered in the middle column between the
  walls) shrinks below ``neck_ratio`` of its baseline and below ``neck_ratio`` of
  the heights near both walls, while both walls hold;
- local rupture: a hole larger than ``min_hole_frac`` of the gel opens inside it;
- global rupture: two or more components larger than ``min_piece_frac`` of the
  gel's baseline area.

Each must hold for ``m_frames`` consecutive good frames, fires once, at the first
frame of the run, with `events.confidence_from_margin` of its margin over the
threshold. The geometric baseline is the first ``baseline_frames`` good frames
with a gel. A bad frame (flash, defocus) or one without a segmented gel is no
evidence: it is skipped, neither extending nor breaking a run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from gelstream.errors import bad_value

from .events import Event, confidence_from_margin
from .segmentation import Segmentation

MASK_EVENTS = ("hourglass", "local_rupture", "global_rupture")
WALL_EVENTS = ("detachment", "hourglass")
NOISE_PAIRS = 50
"""Latest good pairs (before any excess) whose successive span differences give the span's noise."""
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
                 contact_drop: float = 0.5, neck_ratio: float = 0.8, min_hole_frac: float = 0.01,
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
            one_piece = sum(a >= self.min_piece_frac * b["area"] for a in seg.component_areas_px) == 1
            if not holds or not one_piece or b["h_mid"] <= 0 or ft["h_mid"] <= 0:
                return None
            r_base = ft["h_mid"] / b["h_mid"]
            r_sides = ft["h_mid"] / max(min(ft["h_l"], ft["h_r"]), 1e-9)
            r = max(r_base, r_sides)
            return (1 - r) / (1 - self.neck_ratio) if r <= self.neck_ratio else None
        if kind == "local_rupture":
            if seg.area_px <= 0:
                return None
            lab, n = ndimage.label(seg.mask & ~seg.raw)
            if n == 0:
                return None
            biggest = np.bincount(lab.ravel())[1:].max() * seg.factor**2
            frac = biggest / seg.area_px
            return frac / self.min_hole_frac if frac >= self.min_hole_frac else None
        # global rupture: the second-largest piece over the piece threshold
        big = sorted((a for a in seg.component_areas_px if a >= self.min_piece_frac * b["area"]), reverse=True)
        return big[1] / (self.min_piece_frac * b["area"]) if len(big) >= 2 else None

    def update(self, seg: Segmentation, *, index: int, time_s: float, bad: bool = False,
               shift_px: float = 0.0) -> list[Event]:
        """Feed one frame's segmentation; return the events that fire at it.

        ``bad``: the frame is no evidence (skipped); ``shift_px``: the walls' drift since the start, px.
        """
        if bad or seg.area_px <= 0:
            return []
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
        Nodes inside the gel (the earlier frame's mask). The nodes on the gel's top and bottom
        rows are left out (a window on a corner, where the edge along the wall moves, reads a
        mirror-symmetric bias in ``u`` at the two walls); used when it leaves 3 nodes in a band.
    """
    x = np.asarray(x, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    dx = float(np.median(np.diff(x))) if len(x) > 1 else 16.0
    ok = np.isfinite(u)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    if in_gel is not None:
        in_gel = ndimage.binary_erosion(np.asarray(in_gel, bool), structure=np.ones((3, 1), bool), border_value=1)
    out = []
    for side, w in zip((1.0, -1.0), walls_px, strict=True):
        d = side * (x - w)  # distance into the gel
        # from one spacing inside (a window on the wall is half background, which reads a biased u under
        # drift) to ``band_spacings`` more
        cols = (d >= inset_spacings * dx) & (d <= (inset_spacings + band_spacings) * dx)
        sel = ok & cols[None, :]
        if in_gel is not None and (sel & in_gel).sum() >= 3:
            sel = sel & in_gel
        vals = u[sel]
        if vals.size == 0:
            out.append((float("nan"), float("nan"), 0))
            continue
        med = float(np.median(vals))
        # the noise from the scatter about each column's median (a gel contracting towards a wall has a
        # gradient across the band: that is signal, not noise)
        resid = np.concatenate([u[sel[:, j], j] - np.median(u[sel[:, j], j]) for j in np.flatnonzero(sel.any(0))])
        se = 1.4826 * float(np.median(np.abs(resid))) / np.sqrt(vals.size) if vals.size > 1 else float("nan")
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


class WallDetachmentDetector:
    """Live detachment from the walls: the gel's normal motion at a wall, and its edge in the masks.

    Flow evidence, per good pair: the wall-to-wall span shrinks, ``span = u_left - u_right``
    (median normal displacement of the gel windows next to each wall, `wall_flow`). A stage
    drift moves both walls' windows alike and cancels in ``span``; motion along a wall (v)
    never enters. The span holds when it exceeds ``max(floor_px, k_sd * sd0, k_se * se)``
    (``sd0``: its SD over the pre-uncaging pairs when there are at least 2, and its noise from
    the successive differences of the good pairs so far; ``se``: its standard error in this
    pair) for ``m_frames`` consecutive good pairs, or on one pair at ``strong_ratio`` times the
    threshold (a bad frame right after the onset then costs no delay). A marginal first pair
    (under half the next one's ratio) is dropped from the run's start. Which wall let go:
    each wall's normal motion relative to the drift, ``u_left - drift`` and ``drift - u_right``,
    where the drift is the running median of ``(u_left + u_right) / 2`` over the last
    ``drift_window`` good pairs before any excess (both walls hold: their windows move with the
    stage only). A wall is named when its relative motion is at least ``wall_share`` of the span.

    Mask evidence, per good frame: the gel edge's median distance to each wall (walls shifted
    by the accumulated drift) has grown by more than ``mask_tol_px`` over its reference (the
    median over pre-uncaging frames, else the first good frame) for ``m_frames`` frames.

    Bad pairs/frames (flash, defocus, empty) are skipped: they neither extend nor break a run.
    Fires once; ``frame`` is the first pair of the run that confirmed it (for the mask path,
    the start of the flow excess above half the threshold that led up to it, if any).
    """

    def __init__(self, *, walls_px: tuple[float, float], m_frames: int = 2, k_sd: float = 5.0, k_se: float = 6.0,
                 floor_px: float = 0.05, band_spacings: float = 2.0, mask_tol_px: float = 6.0,
                 drift_window: int = 8, wall_share: float = 0.3, strong_ratio: float = 2.0) -> None:
        if m_frames < 1:
            raise bad_value("m_frames", m_frames, "use at least 1 pair")
        if not floor_px > 0:
            raise bad_value("floor_px", floor_px, "use a positive displacement floor, px per frame")
        self.walls_px = (float(walls_px[0]), float(walls_px[1]))
        self.m_frames, self.k_sd, self.k_se, self.floor_px = int(m_frames), float(k_sd), float(k_se), float(floor_px)
        self.band_spacings, self.mask_tol_px = float(band_spacings), float(mask_tol_px)
        self.drift_window, self.wall_share = int(drift_window), float(wall_share)
        self.strong_ratio = float(strong_ratio)
        self._spans: list[float] = []  # good pairs' spans before any excess (their noise, from differences)
        self._pre_span: list[float] = []
        self._pre_gaps: list[tuple[float, float]] = []
        self._gap_ref: tuple[float, float] | None = None
        self._drifts: list[float] = []
        self.drift_px = 0.0  # current drift rate, px per frame (along x)
        self.shift_px = 0.0  # accumulated drift, px
        self._flow_run: list[tuple[int, float, float, WallFlow, float]] = []
        self._mask_run: list[tuple[int, float, float, str]] = []
        self._history: list[tuple[int, float, float]] = []  # (index, time, span / threshold) of good pairs
        self.fired: Event | None = None
        self.last: dict[str, float] = {}

    def set_baseline_end(self, frame: int) -> None:
        """t = 0 was found from the data at ``frame``: the good pairs before it are the span's baseline."""
        self._pre_span = [h[3] for h in self._history if h[0] < frame and np.isfinite(h[3])]
        self._flow_run = [r for r in self._flow_run if r[0] >= frame]

    def walls_now(self) -> tuple[float, float]:
        """The wall columns in the current frame (configured + accumulated drift)."""
        return self.walls_px[0] + self.shift_px, self.walls_px[1] + self.shift_px

    def _threshold(self, flow: WallFlow) -> float:
        terms = [self.floor_px]
        if len(self._pre_span) >= 2:
            terms.append(self.k_sd * float(np.std(self._pre_span, ddof=1)))
        if len(self._spans) >= 5:
            d = np.diff(self._spans[-NOISE_PAIRS:])
            terms.append(self.k_sd * 1.4826 * float(np.median(np.abs(d - np.median(d)))) / np.sqrt(2.0))
        if np.isfinite(flow.span_se):
            terms.append(self.k_se * flow.span_se)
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
        ratio = float("nan")
        if good_flow:
            thr = self._threshold(flow)
            ratio = flow.span / thr
            in_excess = ratio > 1.0
            if not in_excess and not self._flow_run:
                self._spans.append(flow.span)
                del self._spans[:-NOISE_PAIRS]
                self._drifts.append(0.5 * (flow.u_left + flow.u_right))
                self._drifts = self._drifts[-self.drift_window:]
                self.drift_px = float(np.median(self._drifts))
            if pre:
                self._pre_span.append(flow.span)
        self.shift_px += self.drift_px  # the stage moves on during bad pairs too
        self.last = {"span_px": flow.span, "u_left_px": flow.u_left, "u_right_px": flow.u_right,
                     "drift_px": self.drift_px, "ratio": ratio}
        if self.fired is not None:
            return []
        out: list[Event] = []
        if good_flow:
            self._history.append((index, time_s, ratio, flow.span))
            del self._history[:-MAX_HISTORY]
            if ratio > 1.0 and not pre:
                self._flow_run.append((index, time_s, ratio, flow, thr))
            else:
                self._flow_run = []
            if len(self._flow_run) >= self.m_frames or (self._flow_run and ratio >= self.strong_ratio):
                out.append(self._fire_flow())
        if out:
            return out
        if seg is not None and seg.area_px > 0 and not frame_bad:
            gl, gr = edge_gaps(seg, self.walls_now())
            if pre:
                self._pre_gaps.append((gl, gr))
            elif self._gap_ref is None:
                self._gap_ref = ((float(np.nanmedian([g[0] for g in self._pre_gaps])),
                                  float(np.nanmedian([g[1] for g in self._pre_gaps])))
                                 if self._pre_gaps else (gl, gr))
            if self._gap_ref is not None and not pre:
                grow = (gl - self._gap_ref[0], gr - self._gap_ref[1])
                worst = int(np.nanargmax(grow)) if np.isfinite(grow).any() else -1
                if worst >= 0 and grow[worst] > self.mask_tol_px:
                    walls_out = [n for n, g in zip(("left", "right"), grow, strict=True) if g > self.mask_tol_px]
                    self._mask_run.append((index, time_s, grow[worst] / self.mask_tol_px, "+".join(walls_out)))
                else:
                    self._mask_run = []
                if len(self._mask_run) >= self.m_frames:
                    out.append(self._fire_mask())
        return out

    def _fire_flow(self) -> Event:
        run = self._flow_run
        while len(run) > 1 and run[0][2] < 0.5 * run[1][2]:  # a marginal pair just before the real onset
            run = run[1:]
        i, t = run[0][0], run[0][1]
        margin = min(r[2] for r in run)
        flow, thr = self._flow_run[-1][3], self._flow_run[-1][4]
        rel_l, rel_r = flow.u_left - self.drift_px, self.drift_px - flow.u_right
        named = [n for n, a in (("left", rel_l), ("right", rel_r)) if a >= self.wall_share * flow.span]
        wall = "both" if len(named) != 1 else named[0]
        detail = (f"wall={wall}: span shrinking {flow.span:.3f} px/frame ({margin:.1f}x threshold {thr:.3f}) "
                  f"for {len(run)} pair(s); normal motion left {rel_l:+.3f}, right {rel_r:+.3f} px/frame "
                  f"relative to drift {self.drift_px:+.3f}")
        self.fired = Event("detachment", int(i), float(t), confidence_from_margin(margin), detail)
        return self.fired

    def _fire_mask(self) -> Event:
        i, t = self._mask_run[0][0], self._mask_run[0][1]
        # back to the start of the flow excess (above half the threshold) that led up to it
        for j, tj, r, _ in reversed(self._history):
            if j >= i:
                continue
            if not r > 0.5:
                break
            i, t = j, tj
        margin = min(r[2] for r in self._mask_run)
        wall = self._mask_run[-1][3] if self._mask_run[-1][3] in ("left", "right") else "both"
        detail = (f"wall={wall}: gel edge {margin * self.mask_tol_px:.1f} px further from the wall than at the "
                  f"start, for {self.m_frames} frames (masks)")
        self.fired = Event("detachment", int(i), float(t), confidence_from_margin(margin), detail)
        return self.fired
