"""The engine keeps the memory a pair frees for the next pair (no page faults per pair on glibc)."""

import resource
import sys

import numpy as np
import pytest

from gelstream.analysis import piv
from gelstream.analysis.piv_memory import keep_working_memory


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_second_pair_of_the_same_size_takes_almost_no_page_faults():
    rng = np.random.default_rng(5)
    a = (rng.random((512, 512)) * 1000).astype(np.uint16)
    b = np.roll(a, (1, 2), axis=(0, 1))
    assert keep_working_memory()  # glibc took both thresholds
    piv(a, b, preset="balanced")  # the first pair of this size: the heap grows to what it needs
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    field = piv(a, b, preset="balanced")
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    # without it glibc hands the big freed blocks back to the kernel: ~3 200 faults per such pair
    assert faults < 300, faults
    assert np.nanmedian(field.u) == pytest.approx(2.0, abs=0.05)
    assert np.nanmedian(field.v) == pytest.approx(1.0, abs=0.05)
