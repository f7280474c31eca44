"""Stress-relaxation pathways detected from the gel masks, frame by frame.

From each `Segmentation` (the gel between the walls):

- detachment: the gel's contact with a wall (fraction of the gel's rows that
  reach within ``wall_tol_px`` of the wall) falls below ``contact_drop`` of its
  baseline;
- hourglass: the mid-gel height (rows covered in the middle column between the
  walls) shrinks below ``neck_ratio`` of its baseline and below ``neck_ratio`` of
  the heights near both walls, while both walls hold;
- local rupture: a hole larger than ``min_hole_frac`` of the gel opens inside it;
- global rupture: two or more components larger than ``min_piece_frac`` of the
  gel's baseline area.

Each must hold for ``m_frames`` consecutive frames, fires once, at the first
frame of the run, with a confidence in [0.5, 1] that grows with the margin.
The baseline is the first ``baseline_frames`` frames with a gel.

`WallMotionDetector` detects detachment from the flow instead (the windows at
a wall start to move), for frames whose gel has no visible outline.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from gelstream.errors import bad_value

from .events import Event
from .segmentation import Segmentation

MASK_EVENTS = ("detachment", "hourglass", "local_rupture", "global_rupture")
WALL_EVENTS = ("detachment", "hourglass")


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
    """Live detectors of detachment, hourglass, local and global rupture.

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
            raise bad_value("walls_px", None, "give wall columns for detachment/hourglass, or run a free scene")
        self.enabled = tuple(enabled)
        self.walls_px = walls_px
        self.m_frames, self.baseline_frames = int(m_frames), int(baseline_frames)
        self.wall_tol_px, self.contact_drop, self.neck_ratio = wall_tol_px, contact_drop, neck_ratio
        self.min_hole_frac, self.min_piece_frac = min_hole_frac, min_piece_frac
        self._base: list[dict[str, float]] = []
        self.baseline: dict[str, float] | None = None
        self._runs: dict[str, list[tuple[int, float, float]]] = {e: [] for e in self.enabled}
        self.fired: dict[str, Event] = {}

    def _features(self, seg: Segmentation) -> dict[str, float]:
        f = seg.factor
        mask = seg.pieces if seg.pieces is not None else seg.mask
        feats = {"area": seg.area_px}
        if self.walls_px is not None:
            lw, rw = (round(w / f) for w in self.walls_px)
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
        if kind == "detachment":
            drops = [1 - ft[c] / b[c] for c in ("contact_l", "contact_r") if b[c] > 0]
            worst = max(drops, default=0.0)
            return worst if worst >= self.contact_drop else None
        if kind == "hourglass":
            holds = all(ft[c] >= self.contact_drop * b[c] for c in ("contact_l", "contact_r"))
            one_piece = sum(a >= self.min_piece_frac * b["area"] for a in seg.component_areas_px) == 1
            if not holds or not one_piece or b["h_mid"] <= 0 or ft["h_mid"] <= 0:
                return None
            r_base = ft["h_mid"] / b["h_mid"]
            r_sides = ft["h_mid"] / max(min(ft["h_l"], ft["h_r"]), 1e-9)
            r = max(r_base, r_sides)
            return 1 - r if r <= self.neck_ratio else None
        if kind == "local_rupture":
            if seg.area_px <= 0:
                return None
            lab, n = ndimage.label(seg.mask & ~seg.raw)
            if n == 0:
                return None
            biggest = np.bincount(lab.ravel())[1:].max() * seg.factor**2
            frac = biggest / seg.area_px
            return frac if frac >= self.min_hole_frac else None
        # global rupture
        big = [a for a in seg.component_areas_px if a >= self.min_piece_frac * b["area"]]
        return (len(big) - 1) / len(big) if len(big) >= 2 else None

    def update(self, seg: Segmentation, *, index: int, time_s: float) -> list[Event]:
        """Feed one frame's segmentation; return the events that fire at it."""
        if self.baseline is None:
            if seg.area_px > 0:
                self._base.append(self._features(seg))
            if len(self._base) >= self.baseline_frames:
                self.baseline = {k: float(np.median([d[k] for d in self._base])) for k in self._base[0]}
            return []
        ft = self._features(seg) if seg.area_px > 0 else None
        out: list[Event] = []
        for kind in self.enabled:
            if kind in self.fired:
                continue
            margin = self._condition(kind, seg, ft) if ft is not None else (
                1.0 if kind == "detachment" and self.walls_px is not None else None)
            run = self._runs[kind]
            if margin is None:
                run.clear()
                continue
            run.append((index, time_s, margin))
            if len(run) >= self.m_frames:
                i, t, _ = run[0]
                m = min(r[2] for r in run)
                conf = float(np.clip(0.5 + 0.5 * m, 0.5, 1.0))
                ev = Event(kind, int(i), float(t), conf, f"{kind} held {self.m_frames} frames, margin {m:.2f}")
                self.fired[kind] = ev
                out.append(ev)
        return out


class WallMotionDetector:
    """Live detachment from the flow: the windows at a wall start to move.

    While the gel is pinned, the PIV windows next to a wall barely move; when it
    lets go they follow the contracting gel. Per wall, the speed is the median
    displacement magnitude of the grid columns within one grid spacing of the
    wall. After ``baseline_frames`` frames, detachment holds when a wall's speed
    exceeds ``max(ratio * median, median + k_sd * sd, floor_px)`` of its baseline
    for ``m_frames`` consecutive frames. Fires once, at the first frame of the run.

    Parameters
    ----------
    walls_px : (float, float)
        Wall columns, px.
    baseline_frames, m_frames : int
        Baseline length and consecutive frames.
    ratio, k_sd, floor_px : float
        Threshold terms (see above).
    """

    def __init__(self, *, walls_px: tuple[float, float], baseline_frames: int = 5, m_frames: int = 2,
                 ratio: float = 3.0, k_sd: float = 6.0, floor_px: float = 0.02) -> None:
        if baseline_frames < 2:
            raise bad_value("baseline_frames", baseline_frames, "use at least 2 frames")
        self.walls_px = walls_px
        self.baseline_frames, self.m_frames = int(baseline_frames), int(m_frames)
        self.ratio, self.k_sd, self.floor_px = float(ratio), float(k_sd), float(floor_px)
        self._base: list[tuple[float, float]] = []
        self.threshold: tuple[float, float] | None = None
        self._run: list[tuple[int, float, float]] = []
        self.fired: Event | None = None

    def wall_speeds(self, x: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[float, float]:
        """Median displacement magnitude next to the left and right wall (NaN if no column is near)."""
        x = np.asarray(x, dtype=np.float64)
        dx = float(x[1] - x[0]) if len(x) > 1 else np.inf
        sp = np.hypot(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64))
        out = []
        for w in self.walls_px:
            cols = np.abs(x - w) <= dx
            vals = sp[:, cols]
            vals = vals[np.isfinite(vals)]
            out.append(float(np.median(vals)) if vals.size else float("nan"))
        return out[0], out[1]

    def update(self, x: np.ndarray, u: np.ndarray, v: np.ndarray, *, index: int, time_s: float) -> list[Event]:
        """Feed one pair's displacement field (grid ``x``, ``u``, ``v``); return the detachment once."""
        if self.fired is not None:
            return []
        s = self.wall_speeds(x, u, v)
        if self.threshold is None:
            if all(np.isfinite(s)):
                self._base.append(s)
            if len(self._base) >= self.baseline_frames:
                b = np.array(self._base)
                med, sd = np.median(b, axis=0), b.std(axis=0, ddof=1)
                thr = np.maximum.reduce([self.ratio * med, med + self.k_sd * sd, np.full(2, self.floor_px)])
                self.threshold = (float(thr[0]), float(thr[1]))
            return []
        excess = [s[i] / self.threshold[i] for i in (0, 1) if np.isfinite(s[i])]
        worst = max(excess, default=0.0)
        if worst > 1.0:
            self._run.append((index, time_s, worst))
        else:
            self._run = []
        if len(self._run) >= self.m_frames:
            i, t, _ = self._run[0]
            m = min(r[2] for r in self._run)
            conf = float(np.clip(0.5 + 0.5 * (1 - 1 / m), 0.5, 1.0))
            self.fired = Event("detachment", int(i), float(t), conf,
                               f"wall windows moving {m:.1f}x their pinned baseline for {self.m_frames} frames")
            return [self.fired]
        return []
