"""HeapTrim gives the free pages of a thread's glibc arena back to the system (what the aggregator's loop does)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from gelstream.stream.heap_trim import HeapTrim


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def test_trim_returns_a_freed_backlog_of_a_thread_arena():
    trim = HeapTrim(every_s=0.0)
    if not trim.available:
        pytest.skip("no glibc malloc_trim here")
    held: list[np.ndarray] = []

    def backlog() -> None:  # like ZeroMQ's I/O thread: 150 frames of 256 KiB in this thread's arena
        big = np.ones(4 * 2**20 // 8)  # freeing a 4 MiB mapping raises glibc's mmap threshold above 256 KiB
        del big
        held.extend(np.ones(2**18 // 8) for _ in range(150))

    t = threading.Thread(target=backlog)
    t.start()
    t.join()
    last = held[-1]  # the top of the arena stays in use: only a trim gives back what lies below it
    held.clear()
    before = _rss_mib()
    assert trim.tick() and trim.trims == 1
    after = _rss_mib()
    assert before - after > 0.6 * 150 * 0.25, (before, after)  # at least 60 % of the 37.5 MiB freed
    assert last.size == 2**18 // 8


def test_tick_waits_for_its_period():
    trim = HeapTrim(every_s=3600.0)
    assert not trim.tick() and trim.trims == 0
