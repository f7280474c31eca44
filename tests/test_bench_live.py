"""tools/bench_live.py: its recording is the contraction it claims, and its arithmetic (no pipeline run here)."""

import numpy as np
import pytest

from gelstream.analysis import piv
from gelstream.tools import bench_live as bl


def test_the_stack_contracts_uniformly_at_the_stated_rate():
    rate = 0.01
    stack = bl.contraction_stack(256, 3, rate=rate)
    assert stack.dtype == np.uint16 and stack.shape == (3, 256, 256)
    r = piv(stack[1], stack[2], preset="balanced")
    gx, gy = np.meshgrid(r.x, r.y)
    c = (256 - 1) / 2
    ok = r.valid
    # u = -rate (X - c): the slope of u along x and of v along y
    su = np.polyfit(gx[ok] - c, r.u[ok], 1)[0]
    sv = np.polyfit(gy[ok] - c, r.v[ok], 1)[0]
    assert abs(su + rate) < 0.001 and abs(sv + rate) < 0.001


def test_cli_timing_lines_are_read_in_seconds():
    out = "gelstream replay x\n  timings (median): piv 81.0 ms, analysis 3.2 ms, latency 100.5 ms\n" \
          "  timings (p95): piv 90.0 ms, latency 200.0 ms\n"
    assert bl._cli_timings(out) == {"piv": 0.081, "analysis": 0.0032, "latency": 0.1005}
    assert bl._cli_timings(out, "p95") == {"piv": 0.09, "latency": 0.2}
    assert bl._cli_timings("no timings") == {}


def test_sustained_time_is_the_two_length_difference_and_the_in_run_slope():
    # updates: start-up 3 s, then one every 0.25 s
    times = [3.0 + 0.25 * k for k in range(32)]

    def run(wall, cpu_w):
        return {"wall_s": wall, "cpu_s": {"source": 1.0, "worker-0": cpu_w, "aggregator": 2.0, "supervisor": 0.5},
                "rss_peak_bytes": {"worker-0": 2**30}, "startup_s": 3.0, "latency_p50_s": 0.2,
                "latency_p95_s": 0.3, "latency_steady_p50_s": None, "latency_steady_p95_s": 0.4,
                "piv_median_s": 0.1, "mean_hencky_areal": -0.004, "reason": "completed",
                "in_run_s_per_frame": bl.in_run_s_per_frame(times), "startup_phases": {"first_update": 3.0},
                "stage_timings": {}}

    cell = {"engine_s_per_pair": 0.1, "windef_s_per_pair": 1.2, "import_s": 2.0}
    bl.summarise(cell, {10: run(8.0, 1.0), 30: run(12.0, 3.0)}, 10, 30)
    approx = pytest.approx
    assert cell["sustained_s_per_frame"] == approx(0.2)  # (12 - 8) / 20: start-up cancels
    assert cell["in_run_s_per_frame"] == approx(0.25)  # first update to last
    assert cell["overhead_x_engine"] == approx(2.5) and cell["x_windef"] == approx(4.8)
    assert cell["two_length_x_engine"] == approx(2.0)
    assert cell["cpu_s_per_frame"]["workers"] == approx(0.1) and cell["cpu_s_per_frame"]["source"] == 0.0
    assert cell["startup_x_import"] == approx(1.5) and cell["latency_p95_x_piv"] == approx(4.0)  # the steady p95
    assert cell["worker_rss_peak_mib"] == 1024
    table = bl.markdown([{**cell, "size": 512, "preset": "balanced", "workers": 1, "pacing": "max",
                          "truth_hencky_per_step": -0.004}])
    assert "| 0.250 | 0.200 |" in table and "| 400 |" in table


def test_too_few_updates_give_no_in_run_rate():
    assert bl.in_run_s_per_frame([1.0, 2.0, 3.0]) is None
    # a stage that lags and catches up at the end: the burst does not read as speed
    assert bl.in_run_s_per_frame([0.0, 1.0, 2.0, 3.0, 3.01, 3.02, 3.03]) == pytest.approx(3.03 / 6)


def test_start_up_phases_are_read_from_the_run_log():
    import datetime as dt

    t0 = dt.datetime(2026, 12, 16, 17, 0, 0).timestamp()
    log = "\n".join([
        "[pipeline] started aggregator pid 11",
        "[aggregator] 2026-12-16 17:00:01,500 gelstream.aggregator INFO listening: collect=tcp://127.0.0.1:5",
        "[source] 2026-12-16 17:00:01,200 gelstream.source INFO listening: work=tcp://127.0.0.1:6",
        "[aggregator] 2026-12-16 17:00:02,250 gelstream.aggregator INFO run r: 10 tiff frames of uint16 (8, 8)",
        "[worker-0] 2026-12-16 17:00:01,900 gelstream.worker INFO w: run r, PIV {}",
        "[source] 2026-12-16 17:00:02,000 gelstream.source INFO first worker w ready after 0.80 s",
    ])
    ph = bl.startup_phases(log, t0)
    assert ph == {"aggregator_up": 1.5, "source_up": 1.2, "sinks_open": 2.25, "worker_up": 1.9,
                  "first_worker_ready": 2.0}


def test_the_engine_reference_runs_what_a_worker_runs(tmp_path):
    stack = bl.contraction_stack(128, 12)
    path, scene = tmp_path / "s.tif", tmp_path / "s.toml"
    bl.write_stack(path, stack)
    bl.write_scene(scene, "fast", 1.0, path)
    eng = bl.engine_alone(stack, path, scene, threads=1)
    # blocks of 10 (the stream's default): seq 1 and 11 start a block and run without predictor
    assert eng["block_pairs"] == 10 and eng["use_predictor"]
    assert eng["predictor_used"] == [seq % 10 != 1 for seq in range(1, 12)]
    assert eng["pairs"] == 10 and eng["threads"] == 1  # the first (cold) pair is left out of the mean
    assert eng["s_per_pair"] > 0 and eng["first_pair_s"] > 0


def test_the_real_interval_leaves_headroom():
    assert bl.real_interval(0.03, None) == pytest.approx(0.09)  # 3x the engine
    assert bl.real_interval(0.03, 0.08) == pytest.approx(0.16)  # 2x a slower pipeline's sustained time
    assert bl.real_interval(0.001, None) == 0.05


def test_a_cell_is_judged_against_the_single_worker_engine():
    eng = {2: {"s_per_pair": 0.03, "cpu_s_per_pair": 0.05, "threads": 2},
           1: {"s_per_pair": 0.04, "cpu_s_per_pair": 0.04, "threads": 1}}
    again = {2: {"s_per_pair": 0.025, "cpu_s_per_pair": 0.045, "threads": 2},
             1: {"s_per_pair": 0.05, "cpu_s_per_pair": 0.05, "threads": 1}}
    cell = {"workers": 2}
    bl.set_engine(cell, [eng, again], 2)
    assert cell["engine_s_per_pair"] == 0.025 and cell["engine_s_per_pair_runs"] == [0.03, 0.025]
    assert cell["engine_worker_threads"] == 1 and cell["engine_worker_threads_s_per_pair"] == 0.04
