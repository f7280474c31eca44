"""acquisition.checks.trimmed_mean is scipy.stats.trim_mean (the same float), without importing scipy.stats."""

import subprocess
import sys

import numpy as np
import pytest
from scipy.stats import trim_mean

from gelstream.acquisition.checks import robust_mean, trimmed_mean


@pytest.mark.parametrize("n", [1, 2, 9, 10, 11, 1000, 65537])
@pytest.mark.parametrize("proportion", [0.0, 0.1, 0.25, 0.45])
def test_trimmed_mean_is_scipy_trim_mean_exactly(n, proportion):
    rng = np.random.default_rng(n)
    a = rng.normal(100, 5, n)
    a[: max(1, n // 50)] = 1e9  # hot pixels: the trim is what keeps them out
    assert trimmed_mean(a, proportion) == float(trim_mean(a, proportion))


def test_too_big_a_proportion_is_refused_like_scipy():
    with pytest.raises(ValueError, match="Proportion too big"):
        trimmed_mean(np.arange(4.0), 0.8)


def test_a_frame_signal_needs_no_scipy_stats():
    code = ("import sys, numpy as np; from gelstream.acquisition.checks import robust_mean; "
            "robust_mean(np.ones((8, 8))); print('scipy.stats' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
    assert robust_mean(np.full((4, 4), 7, np.uint16)) == 7.0
