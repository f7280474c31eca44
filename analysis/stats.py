"""Statistics between conditions (e.g. free vs pinned, per phase), as the paper does.

- Levene's test of equal variances. ``center='mean'`` is Levene's original
  test, and our default; scipy's default ``center='median'`` is the
  Brown-Forsythe variant. The centre used is returned with the result.
- Two-sample t-test of means, Welch's (unequal variances) unless told otherwise.

NaN samples are dropped (and counted) before testing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats as sps

from gelstream.errors import bad_value


@dataclass(frozen=True)
class TwoSampleTest:
    """A two-sample test.

    Attributes
    ----------
    test : str
        ``'levene'`` or ``'welch_t'`` / ``'student_t'``.
    statistic, p_value : float
        NaN when a sample has fewer than 2 finite values.
    center : str
        Levene's centre (``'mean'``, ``'median'``, ``'trimmed'``), ``''`` for t-tests.
    n_a, n_b : int
        Finite samples used.
    n_dropped : int
        Non-finite samples dropped.
    """

    test: str
    statistic: float
    p_value: float
    center: str
    n_a: int
    n_b: int
    n_dropped: int


def _clean(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    fa, fb = a[np.isfinite(a)], b[np.isfinite(b)]
    return fa, fb, (len(a) - len(fa)) + (len(b) - len(fb))


def levene(a: np.ndarray, b: np.ndarray, *, center: str = "mean") -> TwoSampleTest:
    """Levene's test of equal variances (``center='mean'``: the original; ``'median'``: Brown-Forsythe)."""
    if center not in ("mean", "median", "trimmed"):
        raise bad_value("center", center, "choose 'mean' (Levene), 'median' (Brown-Forsythe) or 'trimmed'")
    fa, fb, nd = _clean(a, b)
    if len(fa) < 2 or len(fb) < 2 or (np.ptp(fa) == 0 and np.ptp(fb) == 0):
        return TwoSampleTest("levene", float("nan"), float("nan"), center, len(fa), len(fb), nd)
    r = sps.levene(fa, fb, center=center)
    return TwoSampleTest("levene", float(r.statistic), float(r.pvalue), center, len(fa), len(fb), nd)


def t_test(a: np.ndarray, b: np.ndarray, *, equal_var: bool = False) -> TwoSampleTest:
    """Two-sample t-test of means: Welch's by default, Student's with ``equal_var=True``."""
    fa, fb, nd = _clean(a, b)
    name = "student_t" if equal_var else "welch_t"
    if len(fa) < 2 or len(fb) < 2 or (np.ptp(fa) == 0 and np.ptp(fb) == 0):
        return TwoSampleTest(name, float("nan"), float("nan"), "", len(fa), len(fb), nd)
    r = sps.ttest_ind(fa, fb, equal_var=equal_var)
    return TwoSampleTest(name, float(r.statistic), float(r.pvalue), "", len(fa), len(fb), nd)


def compare_phases(
    a: np.ndarray, phases_a: np.ndarray, b: np.ndarray, phases_b: np.ndarray, *, center: str = "mean"
) -> dict[int, tuple[TwoSampleTest, TwoSampleTest]]:
    """Levene and Welch tests between two conditions for each phase code present in both.

    Parameters
    ----------
    a, b : numpy.ndarray
        Per-frame values (e.g. ``q_abs``) of each condition.
    phases_a, phases_b : numpy.ndarray
        Phase codes per frame (`timing.phase_labels`).
    center : str
        Levene's centre.

    Returns
    -------
    dict
        ``{phase: (levene, welch)}``.
    """
    a, b = np.asarray(a), np.asarray(b)
    pa, pb = np.asarray(phases_a), np.asarray(phases_b)
    out = {}
    for ph in sorted(set(pa.tolist()) & set(pb.tolist())):
        if ph < 0:
            continue
        out[int(ph)] = (levene(a[pa == ph], b[pb == ph], center=center), t_test(a[pa == ph], b[pb == ph]))
    return out
