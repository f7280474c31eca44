"""t = 0 from the data: the uncaging frame, found where the uncaging channel steps up (or at a UV flash).

The signal is one number per frame, the robust mean of the uncaging channel (NADH/DAPI-like: dim, it
steps up when the caged compound is released) or, for the flash method, of the analysed channel.

Step (`find_step`): frame ``s`` is the uncaging frame when it and the ``confirm - 1`` frames after it all
stand above the level before it by more than the threshold::

    level = median(x[s-3:s])                      (the recent level: bleaching only lowers it)
    noise = 1.4826 MAD(diff(x[s-W:s])) / sqrt(2)  (frame-to-frame noise of the baseline, W = window)
    threshold = max(k_sd * noise, min_rel * |level|)

The first such ``s`` wins. A signal that starts high (the step before or at frame 0) or never steps
has no step: bleaching and noise only lower it or wobble, a one-frame flash falls back at once. With
nothing before it, frame 0 cannot be a step: the clock then keeps t = 0 at the first frame, which is
right for a step at frame 0 as for none.

Flash (`find_flash`): frame ``k`` is a flash when it stands above the level of its neighbours (the
frames before it and the one after) by more than ``max(flash_k_sd * noise, flash_min_rel * |level|)``
and the next frame is back below half of that excess. Frame 0 can be a flash (judged on frame 1).

Confidence: `analysis.events.confidence_from_margin` (the same for every event) of ``margin``, the
smallest rise among the confirming frames as a multiple of the threshold: 0.5 just at the threshold,
1 at three times it.

The uncaging channel (method ``'channel'``) is searched for a step or, failing that, a one-frame flash
(the UV flash excites it; the level may fall back after it); the analysed channel (``'flash'``) for a
flash only. `UncagingClock` applies the same tests online (`find_uncaging` is its offline twin): fed one
frame at a time, it decides once, at the arrival of the last confirming frame (``emitted_frame``), and
maps the source's times to times since uncaging.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from gelstream.analysis.events import confidence_from_margin
from gelstream.errors import bad_value

STEP_MIN_REL = 0.05
STEP_K_SD = 6.0
STEP_CONFIRM = 2
FLASH_MIN_REL = 0.25
FLASH_K_SD = 8.0
WINDOW = 12
LEVEL_FRAMES = 3
METHODS = ("scene", "channel", "flash", "none")


@dataclass(frozen=True)
class UncagingResult:
    """A found uncaging frame.

    Attributes
    ----------
    frame : int
        Position (0-based, in the order fed) of the uncaging frame.
    emitted_at : int
        Position of the frame at whose arrival it was decided (``>= frame``).
    confidence : float
        In [0.5, 1] (module docstring).
    excess : float
        Smallest rise over the level among the confirming frames (signal units).
    threshold : float
        The rise needed (signal units).
    method : str
        ``'channel'`` (a step) or ``'flash'``.
    """

    frame: int
    emitted_at: int
    confidence: float
    excess: float
    threshold: float
    method: str


def noise_sd(x: Sequence[float] | np.ndarray) -> float:
    """Robust frame-to-frame noise SD of a series: ``1.4826 MAD(diff x) / sqrt(2)`` (0 for < 3 finite values)."""
    a = np.asarray(x, np.float64)
    a = a[np.isfinite(a)]
    if a.size < 3:
        return 0.0
    d = np.diff(a)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))


def _step_at(x: np.ndarray, s: int, *, min_rel: float, k_sd: float, confirm: int) -> UncagingResult | None:
    """Is position ``s`` a step (``x`` holds at least ``s + confirm`` values)?"""
    pre = x[max(0, s - WINDOW) : s]
    pre = pre[np.isfinite(pre)]
    post = x[s : s + confirm]
    if pre.size == 0 or post.size < confirm or not np.all(np.isfinite(post)):
        return None
    level = float(np.median(pre[-LEVEL_FRAMES:]))
    threshold = max(k_sd * noise_sd(pre), min_rel * abs(level))
    excess = float(np.min(post - level))
    if not (threshold > 0 and excess > threshold):
        return None
    return UncagingResult(s, s + confirm - 1, confidence_from_margin(excess / threshold), excess, threshold, "channel")


def _flash_at(x: np.ndarray, k: int, *, min_rel: float, k_sd: float) -> UncagingResult | None:
    """Is position ``k`` a one-frame flash (``x`` holds at least ``k + 2`` values)?"""
    if k + 1 >= x.size or not (np.isfinite(x[k]) and np.isfinite(x[k + 1])):
        return None
    pre = x[max(0, k - WINDOW) : k]
    pre = pre[np.isfinite(pre)]
    level = float(np.median(np.r_[pre[-LEVEL_FRAMES:], x[k + 1]]))
    threshold = max(k_sd * noise_sd(pre), min_rel * abs(level))
    excess = float(x[k] - level)
    if not (threshold > 0 and excess > threshold):
        return None
    if pre.size and x[k + 1] - float(np.median(pre[-LEVEL_FRAMES:])) > 0.5 * excess:
        return None  # it stays up: a step, not a flash
    return UncagingResult(k, k + 1, confidence_from_margin(excess / threshold), excess, threshold, "flash")


def find_step(
    signal: Sequence[float] | np.ndarray,
    *,
    min_rel: float = STEP_MIN_REL,
    k_sd: float = STEP_K_SD,
    confirm: int = STEP_CONFIRM,
) -> UncagingResult | None:
    """The first step up of a per-frame signal (module docstring), None when there is none.

    Parameters
    ----------
    signal : array_like
        One value per frame (NaN: no value; such frames are skipped as baseline and cannot confirm).
    min_rel : float
        Smallest rise, as a fraction of the level before it.
    k_sd : float
        Smallest rise, in SDs of the baseline's frame-to-frame noise.
    confirm : int
        Frames from the step on that must all stand above the threshold (>= 1).

    Returns
    -------
    UncagingResult or None
    """
    _check(min_rel=min_rel, k_sd=k_sd, confirm=confirm)
    x = np.asarray(signal, np.float64).ravel()
    for s in range(1, x.size - confirm + 1):
        hit = _step_at(x, s, min_rel=min_rel, k_sd=k_sd, confirm=confirm)
        if hit is not None:
            return hit
    return None


def find_flash(
    signal: Sequence[float] | np.ndarray, *, min_rel: float = FLASH_MIN_REL, k_sd: float = FLASH_K_SD
) -> UncagingResult | None:
    """The first one-frame flash of a per-frame signal (module docstring), None when there is none."""
    _check(min_rel=min_rel, k_sd=k_sd, confirm=1)
    x = np.asarray(signal, np.float64).ravel()
    for k in range(x.size - 1):
        hit = _flash_at(x, k, min_rel=min_rel, k_sd=k_sd)
        if hit is not None:
            return hit
    return None


def _decide(x: np.ndarray, method: str, confirm: int) -> UncagingResult | None:
    """What the arrival of the last value of ``x`` decides (positions relative to ``x``).

    ``'channel'``: a step confirmed now, else a flash of the uncaging channel that has just fallen back
    (the UV flash itself excites it); ``'flash'``: a flash of the analysed channel.
    """
    if method == "channel":
        s = x.size - confirm  # the one step candidate this frame can newly confirm
        hit = _step_at(x, s, min_rel=STEP_MIN_REL, k_sd=STEP_K_SD, confirm=confirm) if s >= 1 else None
        if hit is not None:
            return hit
    k = x.size - 2
    return _flash_at(x, k, min_rel=FLASH_MIN_REL, k_sd=FLASH_K_SD) if k >= 0 else None


def find_uncaging(
    signal: Sequence[float] | np.ndarray, *, method: str = "channel", confirm: int = STEP_CONFIRM
) -> UncagingResult | None:
    """The uncaging frame as `UncagingClock` finds it online, from the whole series at once.

    ``method='channel'``: the first step up (`find_step`) or one-frame flash (`find_flash`) of the
    uncaging channel's signal, whichever is decided first; ``'flash'``: the first flash.
    """
    if method not in ("channel", "flash"):
        raise bad_value("method", method, "choose 'channel' or 'flash'")
    _check(min_rel=STEP_MIN_REL, k_sd=STEP_K_SD, confirm=confirm)
    x = np.asarray(signal, np.float64).ravel()
    keep = WINDOW + confirm + 1
    for p in range(1, x.size):
        lo = max(0, p + 1 - keep)
        hit = _decide(x[lo : p + 1], method, confirm)
        if hit is not None:
            return UncagingResult(lo + hit.frame, p, hit.confidence, hit.excess, hit.threshold, hit.method)
    return None


def _check(*, min_rel: float, k_sd: float, confirm: int) -> None:
    if not min_rel > 0:
        raise bad_value("min_rel", min_rel, "give the smallest relative rise, > 0 (e.g. 0.05)")
    if not k_sd > 0:
        raise bad_value("k_sd", k_sd, "give the smallest rise in noise SDs, > 0 (e.g. 6)")
    if not (isinstance(confirm, int) and confirm >= 1):
        raise bad_value("confirm", confirm, "give the number of confirming frames, an integer >= 1")


class UncagingClock:
    """Finds the uncaging frame online and maps source times to times since uncaging.

    Parameters
    ----------
    method : {'scene', 'channel', 'flash', 'none'}
        ``'channel'``: a step (`find_step`) or a flash (`find_flash`) of the uncaging signal;
        ``'flash'``: a flash (`find_flash`) of the analysed channel's signal; ``'scene'`` and
        ``'none'``: no search (the source's times are kept: the scene's uncaging time, or t = 0 at the
        first frame).
    confirm : int
        Confirming frames of a step.

    Attributes
    ----------
    result : UncagingResult or None
        Once found (positions in feeding order).
    frame : int or None
        Frame index of the uncaging frame, once found.
    emitted_frame : int or None
        Frame index at whose arrival it was found.
    offset_s : float
        Source time of the uncaging frame (0 until found); ``time_s = source time - offset_s``.
    """

    def __init__(self, method: Literal["scene", "channel", "flash", "none"], *, confirm: int = STEP_CONFIRM) -> None:
        if method not in METHODS:
            raise bad_value("method", method, f"choose one of {list(METHODS)}")
        _check(min_rel=STEP_MIN_REL, k_sd=STEP_K_SD, confirm=confirm)
        self.method = method
        self.confirm = confirm
        self.result: UncagingResult | None = None
        self.frame: int | None = None
        self.emitted_frame: int | None = None
        self.offset_s = 0.0
        self.n_seen = 0
        keep = WINDOW + confirm + 1
        self._x: deque[float] = deque(maxlen=keep)
        self._index: deque[int] = deque(maxlen=keep)
        self._time: deque[float] = deque(maxlen=keep)

    @property
    def searching(self) -> bool:
        """Still looking for the uncaging frame."""
        return self.method in ("channel", "flash") and self.result is None

    def update(self, index: int, signal: float | None, time_s: float) -> UncagingResult | None:
        """Feed the next frame (in order); returns the result when this frame decides it, else None.

        Parameters
        ----------
        index : int
            The frame's index.
        signal : float or None
            Its uncaging signal (None or NaN: no value).
        time_s : float
            Its time from the source, s.
        """
        pos = self.n_seen
        self.n_seen += 1
        if not self.searching:
            return None
        self._x.append(float("nan") if signal is None else float(signal))
        self._index.append(int(index))
        self._time.append(float(time_s))
        x = np.asarray(self._x)
        base = pos - (x.size - 1)  # feeding position of x[0]
        hit = _decide(x, self.method, self.confirm)
        if hit is None:
            return None
        at = hit.frame
        self.result = UncagingResult(base + at, pos, hit.confidence, hit.excess, hit.threshold, hit.method)
        self.frame = self._index[at]
        self.emitted_frame = int(index)
        self.offset_s = self._time[at]
        return self.result

    def time_s(self, source_time_s: float) -> float:
        """Time since uncaging of a frame whose source time is ``source_time_s``."""
        return float(source_time_s) - self.offset_s

    def summary(self) -> dict[str, object]:
        """What the run reports: how t = 0 was set, the frame, its confidence, and a sentence."""
        r = self.result
        if self.method == "scene":
            note = "t = 0 from the scene's uncaging_time_s"
        elif r is not None:
            how = {"channel": "step of the uncaging channel", "flash": "flash"}[r.method]
            if r.method == "flash" and self.method == "channel":
                how = "flash in the uncaging channel"
            note = f"uncaging found at frame {self.frame} ({how}), emitted at frame {self.emitted_frame}; t = 0 there"
        elif self.method == "none":
            note = "no uncaging search (no uncaging channel, uncaging_detect): t = 0 at the first frame"
        else:
            what = "step or flash in the uncaging channel" if self.method == "channel" else "flash in the image"
            note = f"no uncaging found (no {what}): t = 0 at the first frame"
        return {
            "method": self.method,
            "found": r is not None,
            "frame": self.frame,
            "emitted_frame": self.emitted_frame,
            "confidence": None if r is None else r.confidence,
            "offset_s": self.offset_s,
            "note": note,
        }
