"""Statistics between conditions (e.g. free vs pinned, per phase), as the paper does.

- Levene's test of equal variances. ``center='median'`` (the Brown-Forsythe
  variant, scipy's default) is our default: on skewed samples Levene's original
  ``center='mean'`` (the paper's) rejected 15 % of equal-variance pairs at
  alpha = 0.05 (docs/numerics.md). The centre used is returned with the result.
- Two-sample t-test of means, Welch's (unequal variances) unless told otherwise;
  Mann-Whitney U (two-sided) for per-run values, which need no normality.
- Frames of one run are not independent: where frames of several runs are
  pooled, `block_bootstrap` resamples whole runs (the blocks) within each
  condition, so its p-value counts runs, not frames.

NaN samples are dropped (and counted) before testing.
"""

from __future__ import annotations

import warnings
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


def levene(a: np.ndarray, b: np.ndarray, *, center: str = "median") -> TwoSampleTest:
    """Levene's test of equal variances (``'median'``: Brown-Forsythe, the default; ``'mean'``: the original)."""
    if center not in ("mean", "median", "trimmed"):
        raise bad_value("center", center, "choose 'mean' (Levene), 'median' (Brown-Forsythe) or 'trimmed'")
    fa, fb, nd = _clean(a, b)
    if len(fa) < 2 or len(fb) < 2 or (np.ptp(fa) == 0 and np.ptp(fb) == 0):
        return TwoSampleTest("levene", float("nan"), float("nan"), center, len(fa), len(fb), nd)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        r = sps.levene(fa, fb, center=center)
    return TwoSampleTest("levene", float(r.statistic), float(r.pvalue), center, len(fa), len(fb), nd)


def t_test(a: np.ndarray, b: np.ndarray, *, equal_var: bool = False) -> TwoSampleTest:
    """Two-sample t-test of means: Welch's by default, Student's with ``equal_var=True``."""
    fa, fb, nd = _clean(a, b)
    name = "student_t" if equal_var else "welch_t"
    if len(fa) < 2 or len(fb) < 2 or (np.ptp(fa) == 0 and np.ptp(fb) == 0):
        return TwoSampleTest(name, float("nan"), float("nan"), "", len(fa), len(fb), nd)
    with warnings.catch_warnings():  # nearly identical samples: scipy warns of precision loss, p is still given
        warnings.simplefilter("ignore", RuntimeWarning)
        r = sps.ttest_ind(fa, fb, equal_var=equal_var)
    return TwoSampleTest(name, float(r.statistic), float(r.pvalue), "", len(fa), len(fb), nd)


def compare_phases(
    a: np.ndarray, phases_a: np.ndarray, b: np.ndarray, phases_b: np.ndarray, *, center: str = "median"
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


def mann_whitney(a: np.ndarray, b: np.ndarray) -> TwoSampleTest:
    """Two-sided Mann-Whitney U test (NaN with fewer than 1 finite value per side or all values tied)."""
    fa, fb, nd = _clean(a, b)
    if len(fa) < 1 or len(fb) < 1 or np.ptp(np.concatenate([fa, fb])) == 0:
        return TwoSampleTest("mann_whitney", float("nan"), float("nan"), "", len(fa), len(fb), nd)
    r = sps.mannwhitneyu(fa, fb, alternative="two-sided")
    return TwoSampleTest("mann_whitney", float(r.statistic), float(r.pvalue), "", len(fa), len(fb), nd)


@dataclass(frozen=True)
class BootstrapResult:
    """Per-run block bootstrap of a pooled statistic's difference between two conditions.

    Attributes
    ----------
    statistic : str
        ``'var'`` or ``'mean'`` (of the pooled frames of each condition).
    difference : float
        ``stat(b) - stat(a)`` on the data.
    ci_low, ci_high : float
        95 % percentile interval of the difference over resamples.
    p_value : float
        Two-sided: twice the smaller fraction of resampled differences on either side of 0 (at least 1/n_boot).
    n_runs_a, n_runs_b : int
        Runs (blocks) with at least one finite frame.
    n_boot : int
        Resamples.
    """

    statistic: str
    difference: float
    ci_low: float
    ci_high: float
    p_value: float
    n_runs_a: int
    n_runs_b: int
    n_boot: int


def block_bootstrap(
    runs_a: list[np.ndarray], runs_b: list[np.ndarray], *, statistic: str = "var", n_boot: int = 2000, seed: int = 0
) -> BootstrapResult:
    """Difference of a pooled statistic between conditions, resampling whole runs (blocks) with replacement.

    Parameters
    ----------
    runs_a, runs_b : list of numpy.ndarray
        Per-frame values of each run of condition a and b (NaN dropped).
    statistic : {'var', 'mean'}
        Statistic of the pooled frames.
    n_boot : int
        Resamples.
    seed : int
        Seed of the resampling (reproducible).

    Returns
    -------
    BootstrapResult
        NaN difference and p with fewer than 2 runs on a side.
    """
    if statistic not in ("var", "mean"):
        raise bad_value("statistic", statistic, "choose 'var' or 'mean'")
    if not (isinstance(n_boot, (int, np.integer)) and n_boot >= 100):
        raise bad_value("n_boot", n_boot, "use at least 100 resamples")
    fn = np.var if statistic == "var" else np.mean
    ra = [x[np.isfinite(x)] for x in (np.asarray(r, np.float64).ravel() for r in runs_a)]
    rb = [x[np.isfinite(x)] for x in (np.asarray(r, np.float64).ravel() for r in runs_b)]
    ra, rb = [r for r in ra if len(r)], [r for r in rb if len(r)]
    nan = float("nan")
    if len(ra) < 2 or len(rb) < 2:
        return BootstrapResult(statistic, nan, nan, nan, nan, len(ra), len(rb), int(n_boot))
    diff = float(fn(np.concatenate(rb)) - fn(np.concatenate(ra)))
    rng = np.random.default_rng(seed)
    d = np.empty(n_boot)
    for k in range(n_boot):
        pa = np.concatenate([ra[i] for i in rng.integers(0, len(ra), len(ra))])
        pb = np.concatenate([rb[i] for i in rng.integers(0, len(rb), len(rb))])
        d[k] = fn(pb) - fn(pa)
    lo, hi = np.percentile(d, [2.5, 97.5])
    p = float(min(1.0, max(2 * min((d <= 0).mean(), (d >= 0).mean()), 1.0 / n_boot)))
    return BootstrapResult(statistic, diff, float(lo), float(hi), p, len(ra), len(rb), int(n_boot))
