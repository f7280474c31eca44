"""Stall (lag) time, rise time and phase labels of a strain series.

Stall time: the baseline is the pre-uncaging samples (``t < 0``, at least 2),
else the first ``baseline_frames`` samples; the strain has left the baseline
when ``|x - mean| > k_sd * sd`` for ``m_frames`` consecutive samples (a single
sample at k = 3 fires falsely often on noise). The stall ends at the first
sample of that run.

Rise time: from 10% to 90% of a robust plateau (the median of the last samples)
measured from the start value, with linear interpolation between samples.

Phases: 0 lag (before the stall ends), 1 contraction (until the 90% time),
2 stationary (after); -1 where undefined.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value

PHASES = {"lag": 0, "contraction": 1, "stationary": 2}


@dataclass(frozen=True)
class Baseline:
    """Mean and sample SD of the baseline and how many samples made it."""

    mean: float
    sd: float
    n: int


def baseline(t_s: np.ndarray, x: np.ndarray, *, baseline_frames: int = 5) -> Baseline:
    """Baseline of a series: pre-uncaging samples if at least 2 exist, else the first ``baseline_frames``."""
    if baseline_frames < 2:
        raise bad_value("baseline_frames", baseline_frames, "use at least 2 samples for a mean and an SD")
    t = np.asarray(t_s, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    pre = np.flatnonzero(t < 0)
    sel = pre if len(pre) >= 2 else np.arange(min(baseline_frames, len(x)))
    vals = x[sel]
    vals = vals[np.isfinite(vals)]
    if len(vals) < 2:
        return Baseline(float("nan"), float("nan"), len(vals))
    return Baseline(float(vals.mean()), float(vals.std(ddof=1)), len(vals))


@dataclass(frozen=True)
class StallResult:
    """Where the strain leaves its baseline.

    Attributes
    ----------
    index : int
        Sample index of the first sample of the run (-1 if never).
    time_s : float
        Its time (NaN if never).
    threshold : float
        ``k_sd * sd``, the deviation that counts.
    baseline : Baseline
    z_min : float
        Smallest ``|x - mean| / sd`` over the run (NaN if never).
    """

    index: int
    time_s: float
    threshold: float
    baseline: Baseline
    z_min: float


def _runs_start(flags: np.ndarray, m: int) -> int:
    if m <= 0 or len(flags) < m:
        return -1
    c = np.convolve(flags.astype(np.int64), np.ones(m, np.int64), mode="valid")
    hits = np.flatnonzero(c == m)
    return int(hits[0]) if len(hits) else -1


def stall_time(
    t_s: np.ndarray, x: np.ndarray, *, k_sd: float = 3.0, m_frames: int = 3, baseline_frames: int = 5
) -> StallResult:
    """Stall time of a strain series (offline form).

    Parameters
    ----------
    t_s : numpy.ndarray
        Times since uncaging, s.
    x : numpy.ndarray
        Strain series (e.g. ``hencky_areal_cum``); NaN samples never count as out.
    k_sd : float
        Threshold in baseline SDs.
    m_frames : int
        Consecutive samples beyond the threshold.
    baseline_frames : int
        Baseline length when fewer than 2 samples precede uncaging.

    Returns
    -------
    StallResult
        Index -1 and NaN time when the series never leaves the baseline; only
        samples after the baseline are searched.
    """
    if not k_sd > 0:
        raise bad_value("stall_k_sd", k_sd, "use a positive number of SDs, e.g. 3")
    if m_frames < 1:
        raise bad_value("stall_m_frames", m_frames, "use at least 1 frame")
    t = np.asarray(t_s, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    b = baseline(t, x, baseline_frames=baseline_frames)
    thr = k_sd * b.sd
    pre = np.flatnonzero(t < 0)
    first = len(pre) if len(pre) >= 2 else min(baseline_frames, len(x))
    if not np.isfinite(thr):
        return StallResult(-1, float("nan"), thr, b, float("nan"))
    with np.errstate(invalid="ignore"):
        out = np.abs(x - b.mean) > thr
    out[:first] = False
    i = _runs_start(out, m_frames)
    if i < 0:
        return StallResult(-1, float("nan"), thr, b, float("nan"))
    with np.errstate(divide="ignore"):
        z = float(np.min(np.abs(x[i : i + m_frames] - b.mean)) / b.sd) if b.sd > 0 else float("inf")
    return StallResult(i, float(t[i]), thr, b, z)


class StallDetector:
    """Live stall detection: feed samples one at a time; fires once.

    Parameters are those of `stall_time`; ``use_pre_uncaging`` says whether
    samples with ``t < 0`` form the baseline (else the first ``baseline_frames``).
    """

    def __init__(self, *, k_sd: float = 3.0, m_frames: int = 3, baseline_frames: int = 5,
                 use_pre_uncaging: bool = True) -> None:
        if not k_sd > 0:
            raise bad_value("stall_k_sd", k_sd, "use a positive number of SDs, e.g. 3")
        if m_frames < 1:
            raise bad_value("stall_m_frames", m_frames, "use at least 1 frame")
        if baseline_frames < 2:
            raise bad_value("baseline_frames", baseline_frames, "use at least 2 samples")
        self.k_sd, self.m_frames, self.baseline_frames = float(k_sd), int(m_frames), int(baseline_frames)
        self.use_pre = use_pre_uncaging
        self._base: list[float] = []
        self._n_pre = 0
        self.baseline: Baseline | None = None
        self._run: list[tuple[int, float, float]] = []
        self.result: tuple[int, float, float] | None = None

    def _freeze(self) -> None:
        v = np.array([b for b in self._base if np.isfinite(b)])
        self.baseline = (Baseline(float(v.mean()), float(v.std(ddof=1)), len(v)) if len(v) >= 2
                         else Baseline(float("nan"), float("nan"), len(v)))

    def update(self, index: int, time_s: float, x: float) -> tuple[int, float, float] | None:
        """Add a sample; return ``(index, time_s, confidence)`` of the stall end once, when it is detected."""
        if self.result is not None:
            return None
        if self.baseline is None:
            if self.use_pre and time_s < 0:
                self._base.append(x)
                self._n_pre += 1
                return None
            if not (self.use_pre and self._n_pre >= 2 and len(self._base) == self._n_pre):
                self._base.append(x)
                if len(self._base) >= self.baseline_frames:
                    self._freeze()
                return None
            self._freeze()
        b = self.baseline
        thr = self.k_sd * b.sd
        if np.isfinite(thr) and np.isfinite(x) and abs(x - b.mean) > thr:
            z = abs(x - b.mean) / b.sd if b.sd > 0 else np.inf
            self._run.append((index, time_s, z))
        else:
            self._run = []
        if len(self._run) >= self.m_frames:
            i, t, _ = self._run[0]
            zmin = min(r[2] for r in self._run)
            conf = float(np.clip(0.5 + (zmin - self.k_sd) / (2 * self.k_sd), 0.5, 1.0))
            self.result = (i, t, conf)
            return self.result
        return None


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


def phase_labels(t_s: np.ndarray, *, stall_time_s: float, t90_s: float) -> np.ndarray:
    """Phase code per sample: 0 lag (t < stall end), 1 contraction (until t90), 2 stationary; -1 if undefined."""
    t = np.asarray(t_s, dtype=np.float64)
    out = np.full(t.shape, -1, np.int8)
    if not np.isfinite(stall_time_s):
        out[np.isfinite(t)] = PHASES["lag"]
        return out
    out[t < stall_time_s] = PHASES["lag"]
    end = t90_s if np.isfinite(t90_s) else np.inf
    out[(t >= stall_time_s) & (t < end)] = PHASES["contraction"]
    out[t >= end] = PHASES["stationary"]
    return out
