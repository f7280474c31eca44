"""Bad frames: a flash, a defocused or an empty frame is no evidence for any detector.

Per frame, `frame_stats` measures, on the frame block-averaged to at most
``max_side_px``:

- ``mean``: the mean intensity (a flash raises it; bleaching lowers it slowly);
- ``contrast``: the 5-95 % percentile spread (a flash that saturates or an
  exposure change moves it);
- ``sharpness``: the energy of a fine band (difference of Gaussians 1.5-3 px)
  over that of a coarse band (4-8 px); a defocused frame loses the fine band,
  while a uniform offset, a gain change (flash, bleaching) or stationary camera
  noise leave the ratio alone. (A 1-2 px band is dominated by camera noise once
  the frame is blurred: on a noisy photo texture it read a defocused frame
  sharper than its neighbours; the 1.5-3 px band read it at 0.23-0.47 of them
  on every texture.)

`FrameQuality` keeps a running robust reference of these (the median over the
last ``ref_frames`` good frames, so that it follows a contraction or bleaching)
and flags a frame whose statistic leaves it by more than a relative tolerance
or ``k_mad`` robust SDs of the last ``history`` good frames' frame-to-frame
changes, whichever is larger (log ratios). The tolerances are one-sided where
the artefact is: a flash is brighter (+15 %), a lost frame much darker (-40 %),
a defocused frame loses its fine band (-30 %); a gel that shrinks fast changes
the mean by less than that per frame. A frame whose segmentation finds no gel while the reference had
one is ``empty``. A pair ``(i-1, i)`` is bad when either frame is bad, or when
its PIV valid fraction falls below ``valid_drop`` of the reference pairs'
(a flash frame therefore spoils two pairs). Three consecutive frames flagged
alike are a new normal (an exposure change, a refocus), not an artefact: the
reference restarts from them (counted as ``reference_resets``).

Until the reference holds three good frames, the reference is the median of
all frames seen, the current one included, and the first frames are re-judged
as each arrives, so a flash among the first frames is still the outlier.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np

from gelstream.errors import bad_value

from .segmentation import block_mean

STATS = ("mean", "contrast", "sharpness")
KEEP_VERDICTS = 1000
"""Verdicts kept with their statistics (the oldest are dropped beyond this: a long run's memory stays flat);
`FrameQuality.frame_bad` still answers for every frame (the bad frames' indices are kept)."""
REASONS = ("flash", "dark", "contrast", "defocus", "empty", "piv_invalid")


@dataclass(frozen=True)
class FrameStats:
    """Image statistics of one frame (see the module docstring)."""

    mean: float
    contrast: float
    sharpness: float


def _dog_energy(a: np.ndarray, s1: float, s2: float) -> float:
    g1 = cv2.GaussianBlur(a, (0, 0), s1, borderType=cv2.BORDER_REFLECT)
    g2 = cv2.GaussianBlur(a, (0, 0), s2, borderType=cv2.BORDER_REFLECT)
    d = g1 - g2
    return float(np.mean(d.astype(np.float64) ** 2))


def frame_stats(image: np.ndarray, *, max_side_px: int = 512) -> FrameStats:
    """Mean, 5-95 % contrast and fine/coarse band-energy sharpness of a frame.

    Parameters
    ----------
    image : numpy.ndarray
        2-D frame, any numeric dtype (NaN/inf read as 0).
    max_side_px : int
        Block-average until the larger side is at most this (the bands are in working px).

    Returns
    -------
    FrameStats
        Zero contrast and sharpness for a constant frame.
    """
    img = np.asarray(image)
    if img.ndim != 2 or min(img.shape) < 4:
        raise bad_value("image", f"shape {img.shape}", "give a 2-D frame of at least 4x4 px")
    factor = max(1, int(np.ceil(max(img.shape) / max_side_px)))
    a = block_mean(img, factor).astype(np.float32)
    sub = a[::2, ::2] if a.size > 65536 else a
    p5, p95 = np.percentile(sub, [5.0, 95.0])
    fine = _dog_energy(a, 1.5, 3.0)
    coarse = _dog_energy(a, 4.0, 8.0)
    sharp = fine / coarse if coarse > 0 else 0.0
    return FrameStats(float(a.mean()), float(p95 - p5), float(sharp))


@dataclass
class QualityVerdict:
    """The verdict on one frame: ``bad`` and why (empty when good)."""

    index: int
    bad: bool
    reasons: tuple[str, ...] = ()
    stats: FrameStats | None = None


@dataclass
class FrameQuality:
    """Running robust reference of frame statistics; flags bad frames and bad pairs.

    Parameters
    ----------
    history : int
        Good frames whose frame-to-frame changes set the robust scale.
    ref_frames : int
        Good frames whose median is the reference level.
    k_mad : float
        Robust SDs (1.4826 MAD of the reference's log statistics) beyond which a statistic is off.
    flash_tol, dark_tol, contrast_tol, sharpness_tol : float
        Smallest log-ratio tolerances: mean up (flash; bleaching of 5 %/min moves the mean
        by < 2 % per 20 s frame), mean down, contrast either way, sharpness down (defocus).
    valid_drop : float
        A pair is bad when its PIV valid fraction is below this fraction of the reference pairs' (a
        collapse: a fast real motion lowers it too, to ~0.6 of the reference, and must stay evidence).
    """

    history: int = 8
    ref_frames: int = 3
    k_mad: float = 6.0
    flash_tol: float = 0.14
    dark_tol: float = 0.5
    contrast_tol: float = 0.5
    sharpness_tol: float = 0.35
    valid_drop: float = 0.35
    _ref: deque = field(default_factory=deque, init=False, repr=False)
    _boot: list = field(default_factory=list, init=False, repr=False)
    _valid_ref: deque = field(default_factory=deque, init=False, repr=False)
    _streak: list = field(default_factory=list, init=False, repr=False)
    _had_gel: bool = field(default=False, init=False, repr=False)
    verdicts: dict = field(default_factory=dict, init=False, repr=False)
    _bad: set = field(default_factory=set, init=False, repr=False)
    counts: dict = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        if self.history < 4:
            raise bad_value("history", self.history, "use at least 4 frames")
        if not 1 <= self.ref_frames <= self.history:
            raise bad_value("ref_frames", self.ref_frames, f"use 1 ... history ({self.history}) frames")
        if not self.k_mad > 0:
            raise bad_value("k_mad", self.k_mad, "use a positive number of robust SDs, e.g. 6")
        if not 0 < self.valid_drop < 1:
            raise bad_value("valid_drop", self.valid_drop, "use a fraction in (0, 1), e.g. 0.35")
        self.counts = {"bad_frames": 0, "bad_pairs": 0, "reference_resets": 0, **{f"bad_{r}": 0 for r in REASONS}}

    # -- frames -------------------------------------------------------------------------------------
    def _scale(self) -> np.ndarray:
        """Robust SD of the reference frames' frame-to-frame log changes (0 with fewer than 4)."""
        if len(self._ref) < 4:
            return np.zeros(len(STATS))
        d = np.diff(np.log(np.maximum(np.array(self._ref, dtype=np.float64), 1e-12)), axis=0)
        return 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0)

    def _reasons(self, vec: np.ndarray, med: np.ndarray, scale: np.ndarray, gel_area_px: float | None) -> list[str]:
        d = np.log(np.maximum(vec, 1e-12)) - med
        reasons: list[str] = []
        if d[0] > max(self.flash_tol, self.k_mad * scale[0]):
            reasons.append("flash")
        elif d[0] < -max(self.dark_tol, self.k_mad * scale[0]):
            reasons.append("dark")
        if abs(d[1]) > max(self.contrast_tol, self.k_mad * scale[1]) and "flash" not in reasons:
            reasons.append("contrast")
        if d[2] < -max(self.sharpness_tol, self.k_mad * scale[2]):
            reasons.append("defocus")
        if gel_area_px is not None and gel_area_px <= 0 and self._had_gel:
            reasons.append("empty")
        return reasons

    def _set(self, index: int, vec: np.ndarray, reasons: list[str], gel_area_px: float | None) -> QualityVerdict:
        old = self.verdicts.get(int(index))
        if old is not None and old.bad:  # a re-judged frame: undo its counts
            self.counts["bad_frames"] -= 1
            for r in old.reasons:
                self.counts[f"bad_{r}"] -= 1
        if reasons:
            self.counts["bad_frames"] += 1
            for r in reasons:
                self.counts[f"bad_{r}"] += 1
        elif gel_area_px is not None and gel_area_px > 0:
            self._had_gel = True
        v = QualityVerdict(int(index), bool(reasons), tuple(reasons), FrameStats(*map(float, vec)))
        self.verdicts[int(index)] = v
        if v.bad:
            self._bad.add(int(index))
        else:
            self._bad.discard(int(index))
        if len(self.verdicts) > KEEP_VERDICTS:  # bounded memory on endless runs
            del self.verdicts[min(self.verdicts)]
        return v

    def add_frame(self, image: np.ndarray, *, index: int, gel_area_px: float | None = None,
                  stats: FrameStats | None = None) -> QualityVerdict:
        """Judge frame ``index`` (call once per frame, in order); returns the verdict.

        ``gel_area_px`` is the segmented gel area (None: not segmented); 0 while earlier
        good frames had a gel is ``empty``. Until the reference holds 3 good frames, every
        frame so far is re-judged against the median of all of them (an early flash is the
        outlier, not its neighbours), so a verdict on one of the first frames can change.
        ``stats``: `frame_stats` of ``image`` when already computed (elsewhere, beforehand).
        """
        st = stats if stats is not None else frame_stats(image)
        vec = np.array([st.mean, st.contrast, st.sharpness], dtype=np.float64)
        if len(self._ref) < 3:
            self._boot.append((int(index), vec, gel_area_px))
            med = np.median(np.log(np.maximum(np.array([b[1] for b in self._boot]), 1e-12)), axis=0)
            zero = np.zeros(len(STATS))
            if len(self._boot) < 3:
                return self._set(index, vec, self._reasons(vec, med, zero, gel_area_px), gel_area_px)
            for j, vj, gj in self._boot:
                self._set(j, vj, self._reasons(vj, med, zero, gj), gj)
            good = [vj for j, vj, _ in self._boot if not self.verdicts[j].bad]
            if len(good) >= 3 or len(self._boot) >= self.history:
                self._ref = deque((good if len(good) >= 3 else [b[1] for b in self._boot])[-self.history:])
                self._boot = []
            return self.verdicts[int(index)]
        med = np.median(np.log(np.maximum(np.array(list(self._ref)[-self.ref_frames:]), 1e-12)), axis=0)
        reasons = self._reasons(vec, med, self._scale(), gel_area_px)
        if reasons:
            self._streak.append((index, vec, tuple(reasons)))
            if len(self._streak) >= 3 and len({s[2] for s in self._streak[-3:]}) == 1:
                # a new normal (exposure change, refocus): restart the reference from it
                self._ref = deque((s[1] for s in self._streak[-3:]), maxlen=self.history)
                self._streak.clear()
                self.counts["reference_resets"] += 1
                reasons = []
        else:
            self._streak.clear()
            self._ref.append(vec)
            while len(self._ref) > self.history:
                self._ref.popleft()
        return self._set(index, vec, reasons, gel_area_px)

    def frame_bad(self, index: int) -> bool:
        """True if frame ``index`` was judged bad (False when never seen)."""
        return int(index) in self._bad

    # -- pairs --------------------------------------------------------------------------------------
    def pair_bad(self, index: int, *, valid_fraction: float = float("nan")) -> tuple[bool, tuple[str, ...]]:
        """Whether the pair ``(index-1, index)`` is bad, and why (call once per pair, after `add_frame`)."""
        reasons: list[str] = []
        for j in (index - 1, index):
            v = self.verdicts.get(int(j))
            if v is not None and v.bad:
                reasons += [f"{r}@{j}" for r in v.reasons]
        vf = float(valid_fraction)
        if np.isfinite(vf):
            if len(self._valid_ref) >= 3:
                ref = float(np.median(self._valid_ref))
                if vf < self.valid_drop * ref:
                    reasons.append("piv_invalid")
                    self.counts["bad_piv_invalid"] += 1
            if not reasons:
                self._valid_ref.append(vf)
                while len(self._valid_ref) > self.history:
                    self._valid_ref.popleft()
        if reasons:
            self.counts["bad_pairs"] += 1
        return bool(reasons), tuple(reasons)
