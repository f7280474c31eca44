"""Stall (lag) time, rise time and phase labels of a strain series.

Pair time stamps: a pair ``(i-1, i)`` is keyed by its later frame ``i`` (``/frames/time_s``
is ``t_i``, since uncaging, and an event's ``frame`` is ``i``); a level reached at the end of
the pair (``hencky_areal_cum``, the boundary strain) belongs to ``t_i``, a rate over the pair
(``hencky_areal / interval_s``) to its middle, ``t_i - interval_s / 2`` (`pair_mid_time`).

Stall time (the paper's definition, Methods "Stall Time"): the first systematic deviation
of the strain signal from the pre-activation noise floor. The baseline is the samples
before uncaging (``t < 0``, at least 2 finite); the signal has left it when
``|x - mean| > k_sd * sd`` with one sign for ``m_frames`` consecutive samples (a single
sample at k = 3 fires falsely often on noise), and the stall ends at the first sample of
that run. ``sd`` is the largest of the baseline SD, ``sd_floor`` and the noise read from the
successive differences of all good samples so far (1.4826 MAD / sqrt 2, once there are 4:
a smooth contraction barely moves it, and it keeps a floor measured on 3-5 pre-uncaging
samples, often half the true noise, from firing on a still gel). Without pre-uncaging
samples there is no noise floor: the result is NaN with ``reason = "no pre-uncaging frames"``,
never a time made up from post-flash samples (a free gel contracting from t = 0 would read
a stall of minutes). Samples flagged ``bad`` (flash, defocus, empty frames) are skipped: they
neither extend nor break a run.

Which signal: the field strain is accumulated from per-pair steps, so its noise is a random
walk and its level leaves any fixed band on a still gel; it is tested on its per-pair step
(``hencky_areal``, a rate). The boundary strain ``0.5 ln(A0/A)`` carries per-frame
segmentation noise, not accumulated noise, and is tested on its level. See docs/detection.md.

Rise time: from 10% to 90% of a robust plateau (the median of the last samples)
measured from the start value, with linear interpolation between samples.

Phases (one definition, live and offline, `PhaseTracker`): 0 lag until the stall end,
1 contraction from there, 2 stationary once the contraction rate (the mean ``|step|`` of
the last ``m_frames`` good pairs) has fallen below ``stationary_frac`` of its peak after at
least ``2 m_frames`` contraction pairs; -1 where no stall detection runs.
"""

from __future__ import annotations

from array import array
from collections import deque
from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value

MAX_REPLAY = 100_000
"""Samples `StallDetector` keeps for `StallDetector.rebase` (t = 0 found from the data later)."""
NOISE_WINDOW = 200
"""Successive differences (the latest) from which `StallDetector` reads the noise."""
PHASES = {"lag": 0, "contraction": 1, "stationary": 2}
NO_PRE_UNCAGING = "no pre-uncaging frames"
NEVER_LEFT = "never left the baseline"
STALL_REASON_CODES = {"": 0, NO_PRE_UNCAGING: 1, NEVER_LEFT: 2}
"""Numeric codes of `StallResult.reason` (for float-only summaries)."""


def pair_mid_time(time_s: float | np.ndarray, interval_s: float) -> float | np.ndarray:
    """Middle of the pair keyed by its later frame's time ``time_s`` (the time a per-pair rate belongs to)."""
    mid = np.asarray(time_s, dtype=np.float64) - 0.5 * float(interval_s)
    return mid if mid.ndim else float(mid)


@dataclass(frozen=True)
class Baseline:
    """Mean and sample SD of the baseline and how many samples made it."""

    mean: float
    sd: float
    n: int


def baseline(t_s: np.ndarray, x: np.ndarray, *, bad: np.ndarray | None = None) -> Baseline:
    """Baseline of a series: its finite, good samples before uncaging (``t < 0``); NaN if fewer than 2."""
    t = np.asarray(t_s, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    sel = (t < 0) & np.isfinite(x)
    if bad is not None:
        sel &= ~np.asarray(bad, bool)
    vals = x[sel]
    if len(vals) < 2:
        return Baseline(float("nan"), float("nan"), len(vals))
    return Baseline(float(vals.mean()), float(vals.std(ddof=1)), len(vals))


@dataclass(frozen=True)
class StallResult:
    """Where the strain leaves its baseline.

    Attributes
    ----------
    index : int
        Sample index of the first sample of the run (-1 if never or undefined).
    time_s : float
        Its time (NaN if never or undefined).
    threshold : float
        ``k_sd * max(sd, sd_floor)``, the deviation that counts (NaN without a baseline).
    baseline : Baseline
    z_min : float
        Smallest ``|x - mean| / max(sd, sd_floor)`` over the run (NaN if never).
    reason : str
        ``""`` when found, else `NO_PRE_UNCAGING` or `NEVER_LEFT`.
    """

    index: int
    time_s: float
    threshold: float
    baseline: Baseline
    z_min: float
    reason: str = ""


def _check_stall(k_sd: float, m_frames: int) -> None:
    if not k_sd > 0:
        raise bad_value("stall_k_sd", k_sd, "use a positive number of SDs, e.g. 3")
    if m_frames < 1:
        raise bad_value("stall_m_frames", m_frames, "use at least 1 frame")


def stall_time(
    t_s: np.ndarray, x: np.ndarray, *, k_sd: float = 3.0, m_frames: int = 3, sd_floor: float = 0.0,
    bad: np.ndarray | None = None,
) -> StallResult:
    """Stall time of a series (offline form of `StallDetector`: the same samples give the same answer).

    Parameters
    ----------
    t_s : numpy.ndarray
        Times since uncaging, s (``t < 0``: the pre-uncaging baseline).
    x : numpy.ndarray
        The signal (per-pair field step strain, or the boundary strain); NaN samples break runs.
    k_sd : float
        Threshold in baseline SDs (the paper: 2-3).
    m_frames : int
        Consecutive good samples beyond the threshold, all on one side.
    sd_floor : float
        Smallest SD used (a noiseless baseline would otherwise make any change count).
    bad : numpy.ndarray of bool, optional
        Samples that are no evidence (skipped).

    Returns
    -------
    StallResult
        Index -1, NaN time and the reason when there is no pre-uncaging baseline or the
        series never leaves it; only samples at ``t >= 0`` are searched.
    """
    _check_stall(k_sd, m_frames)
    t = np.asarray(t_s, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    det = StallDetector(k_sd=k_sd, m_frames=m_frames, sd_floor=sd_floor)
    badv = np.zeros(len(x), bool) if bad is None else np.asarray(bad, bool)
    for i in range(len(x)):
        det.update(i, float(t[i]), float(x[i]), bad=bool(badv[i]))
    return det.finish()


class StallDetector:
    """Live stall detection: feed samples one at a time, in order; fires once.

    Parameters are those of `stall_time`. Samples with ``t < 0`` form the baseline; the
    baseline is frozen at the first sample with ``t >= 0``. Without 2 finite pre-uncaging
    samples it never fires and `finish` gives the reason.
    """

    def __init__(self, *, k_sd: float = 3.0, m_frames: int = 3, sd_floor: float = 0.0) -> None:
        _check_stall(k_sd, m_frames)
        if not sd_floor >= 0:
            raise bad_value("sd_floor", sd_floor, "use a non-negative SD floor")
        self.k_sd, self.m_frames, self.sd_floor = float(k_sd), int(m_frames), float(sd_floor)
        self._base: list[float] = []
        self._last: float | None = None
        self._diffs: list[float] = []
        self.baseline: Baseline | None = None
        self._run: list[tuple[int, float, float]] = []
        self._sign = 0
        self.result: tuple[int, float, float] | None = None
        self._z_min = float("nan")
        # (index, time_s, x, bad) of every sample, kept for `rebase` until the stall is found: compact arrays
        self._samples = (array("q"), array("d"), array("d"), array("b"))

    @property
    def sd(self) -> float:
        """The SD used: the baseline SD, ``sd_floor`` or the successive-difference noise, the largest.

        NaN before the baseline is frozen or without one.
        """
        if self.baseline is None or not np.isfinite(self.baseline.sd):
            return float("nan")
        out = max(self.baseline.sd, self.sd_floor)
        if len(self._diffs) >= 4:
            d = np.asarray(self._diffs)
            out = max(out, 1.4826 * float(np.median(np.abs(d - np.median(d)))) / np.sqrt(2.0))
        return out

    def _freeze(self) -> None:
        v = np.array([b for b in self._base if np.isfinite(b)])
        self.baseline = (Baseline(float(v.mean()), float(v.std(ddof=1)), len(v)) if len(v) >= 2
                         else Baseline(float("nan"), float("nan"), len(v)))

    def update(self, index: int, time_s: float, x: float, *, bad: bool = False) -> tuple[int, float, float] | None:
        """Add a sample; return ``(index, time_s, confidence)`` of the stall end once, when it is detected.

        The confidence is `events.confidence_from_margin` of the smallest ``|x - mean| / threshold`` over the run.
        """
        from .events import confidence_from_margin

        if self.result is not None:
            return None
        if len(self._samples[0]) < MAX_REPLAY:
            for column, value in zip(self._samples, (int(index), float(time_s), float(x), bool(bad)), strict=True):
                column.append(value)
        if not bad and np.isfinite(x):
            if self._last is not None:
                self._diffs.append(float(x) - self._last)
                del self._diffs[:-NOISE_WINDOW]
            self._last = float(x)
        if self.baseline is None:
            if time_s < 0:
                if not bad:
                    self._base.append(float(x))
                return None
            self._freeze()
        if bad:
            return None
        sd = self.sd
        if not np.isfinite(sd) or not np.isfinite(x):
            self._run = []
            return None
        d = float(x) - self.baseline.mean
        thr = self.k_sd * sd  # 0 for a noiseless series (a truth): any change counts
        sign = int(np.sign(d))
        ratio = abs(d) / thr if thr > 0 else float("inf")
        if abs(d) > thr and (not self._run or sign == self._sign):
            self._sign = sign
            self._run.append((index, time_s, ratio))
        elif abs(d) > thr:
            self._sign = sign
            self._run = [(index, time_s, ratio)]
        else:
            self._run = []
        if len(self._run) >= self.m_frames:
            i, t, _ = self._run[0]
            margin = min(r[2] for r in self._run)
            self._z_min = margin * self.k_sd
            self.result = (i, t, confidence_from_margin(margin))
            return self.result
        return None

    def rebase(self, offset_s: float) -> tuple[int, float, float] | None:
        """t = 0 was found from the data: every time so far moves by ``-offset_s`` and the samples now
        before uncaging become the baseline; the samples after it are searched again.

        Returns the stall end if it lies among the samples already seen (else None, and the
        search goes on with the next `update`).
        """
        samples, self.result = self._samples, None
        self.__init__(k_sd=self.k_sd, m_frames=self.m_frames, sd_floor=self.sd_floor)
        hit = None
        for i, t, x, bad in zip(*samples, strict=True):
            hit = self.update(i, t - float(offset_s), x, bad=bool(bad)) or hit
        return hit

    def finish(self) -> StallResult:
        """The result so far as a `StallResult` (with the reason when there is none)."""
        if self.baseline is None:
            self._freeze()
        b = self.baseline
        thr = self.k_sd * self.sd if np.isfinite(self.sd) else float("nan")
        if b.n < 2:
            return StallResult(-1, float("nan"), thr, b, float("nan"), NO_PRE_UNCAGING)
        if self.result is None:
            return StallResult(-1, float("nan"), thr, b, float("nan"), NEVER_LEFT)
        i, t, _ = self.result
        return StallResult(int(i), float(t), thr, b, self._z_min, "")


@dataclass(frozen=True)
class RiseResult:
    """10%-90% rise of a series.

    Attributes
    ----------
    rise_time_s, t10_s, t90_s : float
        NaN when undefined (no amplitude, never reached).
    start, plateau : float
        Start value and robust plateau.
    """

    rise_time_s: float
    t10_s: float
    t90_s: float
    start: float
    plateau: float


def _crossing(t: np.ndarray, y: np.ndarray, level: float) -> float:
    above = y >= level
    idx = np.flatnonzero(above)
    if not len(idx):
        return float("nan")
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    y0, y1 = y[i - 1], y[i]
    return float(t[i - 1] + (level - y0) * (t[i] - t[i - 1]) / (y1 - y0))


def rise_time(
    t_s: np.ndarray, x: np.ndarray, *, low: float = 0.1, high: float = 0.9,
    plateau_frames: int | None = None, start_index: int = 0,
) -> RiseResult:
    """Rise time from ``low`` to ``high`` of the plateau, with linear interpolation.

    Parameters
    ----------
    t_s, x : numpy.ndarray
        The series (either sign: contraction is negative strain; the amplitude's sign is followed).
    low, high : float
        Fractions of the amplitude (0 < low < high < 1).
    plateau_frames : int, optional
        Last finite samples whose median is the plateau (default: 10% of them, at least 3).
    start_index : int
        Sample the rise is measured from (e.g. the stall end); its value is the start.

    Returns
    -------
    RiseResult
    """
    if not 0 < low < high < 1:
        raise bad_value("(low, high)", (low, high), "use 0 < low < high < 1, e.g. (0.1, 0.9)")
    t = np.asarray(t_s, dtype=np.float64)[start_index:]
    y = np.asarray(x, dtype=np.float64)[start_index:]
    fin = np.isfinite(y) & np.isfinite(t)
    t, y = t[fin], y[fin]
    nan = float("nan")
    if len(y) < 2:
        return RiseResult(nan, nan, nan, nan, nan)
    n_pl = plateau_frames or max(3, len(y) // 10)
    start = float(y[0])
    plateau = float(np.median(y[-min(n_pl, len(y)) :]))
    amp = plateau - start
    if amp == 0:
        return RiseResult(nan, nan, nan, start, plateau)
    s = (y - start) / amp
    t10 = _crossing(t, s, low)
    t90 = _crossing(t, s, high)
    return RiseResult(t90 - t10, t10, t90, start, plateau)


class PhaseTracker:
    """Lag / contraction / stationary, pair by pair (the one phase definition, live and offline).

    Lag until the stall ends (`start_contraction`); contraction until the mean ``|step|``
    of the last ``m_frames`` good pairs falls below ``stationary_frac`` of its running peak,
    after at least ``2 * m_frames`` contraction pairs; then stationary for good.

    Parameters
    ----------
    m_frames : int
        Pairs in the rate average.
    stationary_frac : float
        Fraction of the peak rate below which the gel is stationary.
    """

    def __init__(self, *, m_frames: int = 3, stationary_frac: float = 0.1) -> None:
        if m_frames < 1:
            raise bad_value("m_frames", m_frames, "use at least 1 pair")
        if not 0 < stationary_frac < 1:
            raise bad_value("stationary_frac", stationary_frac, "use a fraction in (0, 1), e.g. 0.1")
        self.m, self.frac = int(m_frames), float(stationary_frac)
        self.phase = PHASES["lag"]
        self._rates: deque[float] = deque(maxlen=self.m)  # the last m rates (their mean), and how many so far
        self._n_rates = 0
        self._peak = 0.0

    def start_contraction(self) -> None:
        """The stall has ended (from the lag phase only)."""
        if self.phase == PHASES["lag"]:
            self.phase = PHASES["contraction"]

    def update(self, step: float, *, bad: bool = False) -> int:
        """Add one pair's step strain (after `start_contraction` if the stall ended at it); return the phase."""
        if self.phase == PHASES["contraction"] and not bad and np.isfinite(step):
            self._rates.append(abs(float(step)))
            self._n_rates += 1
            recent = float(np.mean(self._rates))
            self._peak = max(self._peak, recent)
            if self._n_rates >= 2 * self.m and recent < self.frac * self._peak:
                self.phase = PHASES["stationary"]
        return self.phase


def phase_labels(step: np.ndarray, *, stall_index: int, m_frames: int = 3, stationary_frac: float = 0.1,
                 bad: np.ndarray | None = None) -> np.ndarray:
    """Phase code per pair from the per-pair step strain and the stall-end index (`PhaseTracker` offline).

    ``stall_index`` < 0 (no stall end found) labels every pair lag.
    """
    x = np.asarray(step, dtype=np.float64)
    badv = np.zeros(len(x), bool) if bad is None else np.asarray(bad, bool)
    tr = PhaseTracker(m_frames=m_frames, stationary_frac=stationary_frac)
    out = np.empty(len(x), np.int8)
    for i in range(len(x)):
        if i == stall_index:
            tr.start_contraction()
        out[i] = tr.update(float(x[i]), bad=bool(badv[i]))
    return out
