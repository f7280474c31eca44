"""run.h5: the DESIGN §7 layout, values round-trip, SWMR readers during a run, crash safety, overwrite."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from gelstream.acquisition import open_source
from gelstream.analysis.events import Event
from gelstream.errors import ConfigError, InputError, OutputExistsError
from gelstream.stream.scene import scene_from_dict
from gelstream.stream.sinks import HDF5_SCHEMA_VERSION, open_sinks
from gelstream.stream.sinks.hdf5_sink import KNOWN_METRICS
from gelstream.stream.sinks.readback import open_live, read_h5
from gelstream.stream.sinks.truth_grid import compact_truth, truth_on_grid
from gelstream.tests.sink_helpers import GRID_X, GRID_Y, expected_u, make_frame, make_result, make_scene

N_PAIRS = 6


def _open(tmp_path, scene=None, **kw):
    scene = scene or make_scene(rerun=False)
    (sink,) = open_sinks(tmp_path, scene, run_id=kw.pop("run_id", "run-1"), versions={"gelstream": "0.1.0"},
                         overwrite=kw.pop("overwrite", False), has_truth=kw.pop("has_truth", False))  # fmt: skip
    return sink


def test_layout_names_and_values_round_trip(tmp_path):
    scene = make_scene(rerun=False)
    sink = _open(tmp_path, scene)
    for i in range(N_PAIRS + 1):
        sink.write_frame(make_frame(i))
        if i:
            sink.write_result(make_result(i))
    sink.write_event(Event("detachment", 5, 6.0, 0.75, "both walls", emitted_frame=7))
    sink.write_event(Event("stall_end", 3, 2.0, 0.5))  # never stamped: -1
    sink.close({"reason": "completed", "counts": {"frames": N_PAIRS + 1}})
    with h5py.File(tmp_path / "run.h5", "r") as f:
        names = set()
        f.visit(names.add)
        must = {"frames/index", "frames/time_s", "frames/image", "piv/x", "piv/y", "piv/u", "piv/v", "piv/valid",
                "events", *(f"metrics/{m}" for m in KNOWN_METRICS), "maps/strain_xx", "maps/mask"}  # fmt: skip
        assert must <= names
        assert f["frames/image"].chunks == (1, 48, 64) and f["frames/image"].compression == "gzip"
        assert f["frames/image"].shuffle
        assert set(f["events"].dtype.names) == {"kind", "frame", "emitted_frame", "time_s", "confidence",
                                                 "detail"}
    h = read_h5(tmp_path / "run.h5")
    assert h["attrs"]["schema_version"] == HDF5_SCHEMA_VERSION and h["attrs"]["run_id"] == "run-1"
    assert scene_from_dict(h["attrs"]["scene"]) == scene
    assert h["attrs"]["versions"] == {"gelstream": "0.1.0"}
    assert h["attrs"]["run_stop"]["reason"] == "completed"
    assert h["attrs"]["sink_counts"]["results"] == N_PAIRS
    np.testing.assert_array_equal(h["frames"]["index"], np.arange(1, N_PAIRS + 1))
    np.testing.assert_allclose(h["frames"]["time_s"], 2.0 * np.arange(1, N_PAIRS + 1) - 4.0)
    assert h["frames"]["n_images"] == N_PAIRS + 1
    with h5py.File(tmp_path / "run.h5", "r") as f:
        np.testing.assert_array_equal(f["frames/image"][3], make_frame(3).image)
        np.testing.assert_array_equal(f["frames/image_index"][()], np.arange(N_PAIRS + 1))
    np.testing.assert_array_equal(h["piv"]["x"], GRID_X)
    np.testing.assert_array_equal(h["piv"]["y"], GRID_Y)
    for t, i in enumerate(range(1, N_PAIRS + 1)):
        np.testing.assert_array_equal(h["piv"]["u"][t], expected_u(i))
        np.testing.assert_array_equal(h["piv"]["v"][t], -expected_u(i))
        assert h["piv"]["valid"][t].sum() == len(GRID_X) * len(GRID_Y) - 1
        assert h["maps"]["strain_xx"][t][0, 0] == pytest.approx(0.5 * i)
    np.testing.assert_allclose(h["metrics"]["hencky_areal"], -0.001 * np.arange(1, N_PAIRS + 1))
    np.testing.assert_allclose(h["metrics"]["q_abs"], 0.1 * np.arange(1, N_PAIRS + 1))
    assert all(len(v) == N_PAIRS for v in h["metrics"].values())
    assert np.isnan(h["metrics"]["kurtosis"]).all()  # never computed: NaN, with the same length
    assert h["events"] == [{"kind": "detachment", "frame": 5, "emitted_frame": 7, "time_s": 6.0, "confidence": 0.75,
                            "detail": "both walls"},
                           {"kind": "stall_end", "frame": 3, "emitted_frame": -1, "time_s": 2.0, "confidence": 0.5,
                            "detail": ""}]  # fmt: skip


def test_missing_and_late_metrics_keep_length_t(tmp_path):
    sink = _open(tmp_path)
    sink.write_frame(make_frame(0))
    for i in range(1, N_PAIRS + 1):
        metrics = {"hencky_areal": -0.001 * i}
        if i != 3:
            metrics["activity"] = float(i)
        if i >= 4:
            metrics["late_metric"] = 10.0 * i  # first seen after SWMR started
        maps = {"late_map": np.full((3, 4), float(i), np.float32)} if i >= 5 else {}
        sink.write_frame(make_frame(i))
        sink.write_result(make_result(i, metrics=metrics, maps=maps))
    assert sink.swmr
    sink.close({"reason": "completed"})
    h = read_h5(tmp_path / "run.h5")
    np.testing.assert_array_equal(h["metrics"]["activity"], [1, 2, np.nan, 4, 5, 6])
    np.testing.assert_array_equal(h["metrics"]["late_metric"], [np.nan] * 3 + [40.0, 50.0, 60.0])
    assert h["maps"]["late_map"].shape == (N_PAIRS, 3, 4)
    assert np.isnan(h["maps"]["late_map"][:4]).all() and h["maps"]["late_map"][5, 0, 0] == 6.0
    assert h["attrs"]["sink_counts"]["late_metrics"] == 2


def test_truth_of_the_synthetic_source_on_the_piv_grid(tmp_path):
    scene = make_scene(rerun=False, n_frames=8, detach_frame=5)
    src = open_source(scene)
    sink = _open(tmp_path, scene, has_truth=True)
    hs = []
    for frame in src:
        sink.write_frame(frame)
        if frame.index:
            sink.write_result(make_result(frame.index, truth=frame.truth))
            hs.append(frame.truth["mean_areal_hencky"])
    sink.close({"reason": "completed"})
    h = read_h5(tmp_path / "run.h5")
    assert h["truth_attrs"]["detach_frame"] == 5
    np.testing.assert_array_equal(h["truth"]["detached"], [int(i >= 5) for i in range(1, 8)])
    np.testing.assert_allclose(h["truth"]["mean_areal_hencky"], hs)
    cx, cy = (64 - 1) / 2, (48 - 1) / 2
    yy, xx = np.meshgrid(GRID_Y, GRID_X, indexing="ij")
    for t, hk in enumerate(hs):
        # pinned (frames < 5): the walls hold x, all of 0.5 ln J is along y; detached: isotropic
        rx, ry = (1.0, np.exp(2 * hk)) if t + 1 < 5 else (np.exp(hk), np.exp(hk))
        np.testing.assert_allclose(h["truth"]["u"][t], (rx - 1) * (xx - cx), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(h["truth"]["v"][t], (ry - 1) * (yy - cy), rtol=1e-5, atol=1e-7)


def test_truth_on_grid_from_pixel_grid_and_from_its_own_grid():
    yy, xx = np.mgrid[0:40, 0:50].astype(np.float64)
    linear = 0.02 * xx - 0.03 * yy + 1.0  # bilinear interpolation reproduces a linear field exactly
    gx, gy = np.array([4.5, 20.0, 33.25]), np.array([3.0, 17.5])
    expect = 0.02 * gx[None, :] - 0.03 * gy[:, None] + 1.0
    np.testing.assert_allclose(truth_on_grid({"u_px": linear}, "u_px", gx, gy), expect, rtol=1e-6)
    tx, ty = np.arange(0.0, 50.0, 5.0), np.arange(0.0, 40.0, 4.0)  # a coarse truth grid (e.g. lattice nodes)
    coarse = 0.02 * tx[None, :] - 0.03 * ty[:, None] + 1.0
    truth = {"u_px": coarse, "truth_x_px": tx, "truth_y_px": ty}
    np.testing.assert_allclose(truth_on_grid(truth, "u_px", gx, gy), expect, rtol=1e-6)


def test_compacted_truth_is_what_run_h5_stores_and_a_fraction_of_the_bytes():
    # the aggregator holds each frame until its pair's field comes and keeps only this (compact_truth)
    scene = make_scene(rerun=False, n_frames=3, detach_frame=1)
    frame = list(open_source(scene))[2]
    full = frame.truth
    small = compact_truth(full, GRID_X, GRID_Y)
    for key in ("u_px", "v_px"):
        assert small[key].shape == (GRID_Y.size, GRID_X.size) and small[key].dtype == np.float32
        np.testing.assert_array_equal(truth_on_grid(small, key, GRID_X, GRID_Y),
                                      truth_on_grid(full, key, GRID_X, GRID_Y))
        assert small[key].nbytes * 10 < full[key].nbytes
    cx, cy = (64 - 1) / 2, (48 - 1) / 2  # detached: isotropic 0.5 ln J about the frame's centre
    r = np.exp(full["mean_areal_hencky"])
    yy, xx = np.meshgrid(GRID_Y, GRID_X, indexing="ij")
    np.testing.assert_allclose(small["u_px"], (r - 1) * (xx - cx), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(small["v_px"], (r - 1) * (yy - cy), rtol=1e-5, atol=1e-7)
    assert small["mean_areal_hencky"] == full["mean_areal_hencky"] and "u_px" in full and full["u_px"].ndim == 2
    on_own_grid = {"u_px": np.zeros((3, 4)), "truth_x_px": np.arange(4.0), "truth_y_px": np.arange(3.0)}
    assert compact_truth(on_own_grid, GRID_X, GRID_Y) is on_own_grid  # lattice nodes: already small
    assert compact_truth({"mean_areal_hencky": 0.0}, GRID_X, GRID_Y) == {"mean_areal_hencky": 0.0}


def test_extra_scalar_truth_and_truth_meta_from_run_stop(tmp_path):
    scene = scene_from_dict({"source": {"kind": "tiff", "path": str(tmp_path)}, "outputs": {"rerun": False}})
    sink = _open(tmp_path, scene, has_truth=True)
    for i in (1, 2, 3):
        truth = {"mean_areal_hencky": -0.01 * i, "detached": i >= 3, "n_pinned": 10 - i, "label": "x"}
        if i == 3:
            truth["late_force"] = 1.5
        sink.write_result(make_result(i, truth=truth))
    sink.close({"reason": "completed", "truth_meta": {"detach_frame": 3, "walls": [2, 3]}})
    h = read_h5(tmp_path / "run.h5")
    np.testing.assert_array_equal(h["truth"]["n_pinned"], [9, 8, 7])
    np.testing.assert_array_equal(h["truth"]["late_force"], [np.nan, np.nan, 1.5])
    assert "label" not in h["truth"] and "u" in h["truth"] and np.isnan(h["truth"]["u"]).all()
    assert h["truth_attrs"]["detach_frame"] == 3
    assert json.loads(h["truth_attrs"]["truth_meta"])["walls"] == [2, 3]


def test_swmr_reader_in_another_process_sees_the_run_grow(tmp_path):
    n = 15
    ready = tmp_path / "reader_ready"
    cmd = [sys.executable, "-m", "gelstream.tests.sink_helpers", str(tmp_path), str(n), "0.05", str(ready)]
    writer = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    reader_code = f"""
import json, time, h5py, numpy as np
from gelstream.tests.sink_helpers import expected_u
seen, ok = [], True
with h5py.File({str(tmp_path / "run.h5")!r}, "r", libver="latest", swmr=True) as f:
    idx, u = f["frames/index"], f["piv/u"]
    open({str(ready)!r}, "w").close()
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end:
        idx.refresh(); u.refresh()
        k = min(idx.shape[0], u.shape[0])  # a flush in progress may show one dataset's new row before another's
        if not seen or seen[-1] != k:
            seen.append(k)
            if k:
                ok &= bool(np.array_equal(u[k - 1], expected_u(int(idx[k - 1]))))
        if k >= {n}:
            break
        time.sleep(0.02)
print(json.dumps({{"seen": seen, "ok": ok}}))
"""
    reader = None
    try:
        assert writer.stdout.readline().strip() == "pair 1"  # SWMR is on once the first pair is written
        reader = subprocess.Popen([sys.executable, "-c", reader_code], stdout=subprocess.PIPE, text=True)
        out, _ = reader.communicate(timeout=60)
        writer.wait(timeout=60)
    finally:
        for proc in (writer, reader):
            if proc is not None and proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
            if proc is not None and proc.stdout is not None:
                proc.stdout.close()
    result = json.loads(out)
    assert result["ok"]
    assert result["seen"][-1] == n
    assert len([k for k in result["seen"] if 0 < k < n]) >= 3  # read while it was being written
    assert writer.returncode == 0


def test_open_live_reads_from_the_moment_the_writer_starts(tmp_path):
    """No BlockingIOError window: the reader opens before the first pair and sees the rows arrive."""
    go = tmp_path / "go"
    cmd = [sys.executable, "-m", "gelstream.tests.sink_helpers", str(tmp_path), "6", "0.02", str(go)]
    writer = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        with open_live(tmp_path / "run.h5", timeout_s=60) as f:  # waits for the file to appear, then opens at once
            idx = f["frames/index"]
            q = f["metrics/q_abs"]
            assert q.attrs["units"] == "1"
            first = idx.shape[0]
            go.touch()
            assert writer.stdout.readline().strip() == "pair 1"
            deadline = time.monotonic() + 30
            while idx.shape[0] < 6 and time.monotonic() < deadline:
                time.sleep(0.02)
                idx.refresh()
                q.refresh()
            assert first <= 1 and idx.shape[0] == 6 and q.shape[0] == 6
            np.testing.assert_allclose(q[()], 0.1 * np.arange(1, 7))
        writer.wait(timeout=60)
    finally:
        if writer.poll() is None:
            os.kill(writer.pid, signal.SIGKILL)
            writer.wait(timeout=10)
        writer.stdout.close()
    assert writer.returncode == 0


def test_open_live_names_a_file_that_never_appears(tmp_path):
    with pytest.raises(InputError, match=r"run\.h5 does not exist \(yet\) after 0\.2 s"):
        open_live(tmp_path / "run.h5", timeout_s=0.2)


def test_killed_writer_loses_nothing_flushed(tmp_path):
    writer = subprocess.Popen([sys.executable, "-m", "gelstream.tests.sink_helpers", str(tmp_path), "50", "0.05"],
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        for _ in range(8):
            line = writer.stdout.readline().strip()
        assert line == "pair 8"
    finally:
        os.kill(writer.pid, signal.SIGKILL)
        writer.wait(timeout=10)
        writer.stdout.close()
    with pytest.raises(OSError, match="already open for write"):
        h5py.File(tmp_path / "run.h5", "r")  # the dead writer's flag: read_h5 falls back to SWMR mode
    h = read_h5(tmp_path / "run.h5")
    t = len(h["frames"]["index"])
    assert t >= 8
    np.testing.assert_array_equal(h["frames"]["index"], np.arange(1, t + 1))
    for row in range(t):
        np.testing.assert_array_equal(h["piv"]["u"][row], expected_u(row + 1))
    assert h["events"][0]["kind"] == "stall_end"
    assert "run_stop" not in h["attrs"]


def test_overwrite_is_refused_unless_asked(tmp_path):
    _open(tmp_path).close({"reason": "completed"})
    before = (tmp_path / "run.h5").read_bytes()
    with pytest.raises(OutputExistsError) as ei:
        _open(tmp_path)
    assert str(tmp_path / "run.h5") in str(ei.value) and "--overwrite" in str(ei.value)
    assert (tmp_path / "run.h5").read_bytes() == before
    sink = _open(tmp_path, overwrite=True, run_id="run-2")
    sink.close({"reason": "completed"})
    assert read_h5(tmp_path / "run.h5")["attrs"]["run_id"] == "run-2"


def test_out_dir_that_is_a_file_is_a_config_error(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ConfigError, match="--out"):
        open_sinks(tmp_path / "afile", make_scene(), run_id="r", versions={}, overwrite=False, has_truth=False)


def test_nothing_is_created_when_one_output_exists(tmp_path):
    (tmp_path / "run.rrd").write_bytes(b"precious")
    with pytest.raises(OutputExistsError, match=r"run\.rrd"):
        open_sinks(tmp_path, make_scene(), run_id="r", versions={}, overwrite=False, has_truth=False)
    assert not (tmp_path / "run.h5").exists()
    assert (tmp_path / "run.rrd").read_bytes() == b"precious"


def test_close_is_idempotent_and_bad_data_is_counted_not_raised(tmp_path):
    sink = _open(tmp_path)
    sink.write_frame(make_frame(0))
    sink.write_frame(make_frame(1))
    wrong = make_frame(2)
    sink.write_frame(type(wrong)(index=2, time_s=0.0, image=np.zeros((10, 10), np.uint16)))
    sink.write_result(make_result(1))
    sink.write_result(make_result(2, maps={"strain_xx": np.zeros((2, 2), np.float32)}))
    sink.write_event(Event("local_rupture", 2, 0.0, 1.0, "é" * 300))  # over 256 bytes: cut on a character
    sink.close({"reason": "completed"})
    sink.close({"reason": "again"})
    sink.write_result(make_result(3))  # after close: ignored
    h = read_h5(tmp_path / "run.h5")
    counts = h["attrs"]["sink_counts"]
    assert counts["skipped_frames"] == 1 and counts["skipped_maps"] == 1 and counts["results"] == 2
    assert h["attrs"]["run_stop"]["reason"] == "completed"
    assert len(h["frames"]["index"]) == 2
    assert h["events"][0]["detail"] == "é" * 128


def test_none_metric_is_nan_and_a_non_number_is_counted(tmp_path):
    sink = _open(tmp_path, make_scene(rerun=False, keep_frames=False))
    sink.write_result(make_result(1, metrics={"hencky_areal": None, "q_abs": np.float32(0.25), "phase": "stall"}))
    sink.write_result(make_result(2, metrics={"hencky_areal": -0.5, "q_abs": 0.5}))
    sink.close({"reason": "completed"})
    h = read_h5(tmp_path / "run.h5")
    np.testing.assert_array_equal(h["metrics"]["hencky_areal"], [np.nan, -0.5])
    np.testing.assert_array_equal(h["metrics"]["q_abs"], [0.25, 0.5])
    assert np.isnan(h["metrics"]["phase"]).all()  # named at the first pair, never a number
    assert h["attrs"]["sink_counts"]["skipped_metrics"] == 1


@pytest.mark.parametrize("compression", ["gzip", "none"])
def test_frame_compression_choices_round_trip(tmp_path, compression):
    sink = _open(tmp_path, make_scene(rerun=False, frames_compression=compression))
    sink.write_frame(make_frame(0))
    sink.close({"reason": "completed"})
    with h5py.File(tmp_path / "run.h5", "r") as f:
        assert f["frames/image"].compression == (None if compression == "none" else compression)
        np.testing.assert_array_equal(f["frames/image"][0], make_frame(0).image)


def test_keep_frames_off_stores_no_images(tmp_path):
    sink = _open(tmp_path, make_scene(rerun=False, keep_frames=False))
    sink.write_frame(make_frame(0))
    sink.write_result(make_result(1))
    assert sink.swmr  # nothing to wait for
    sink.close({"reason": "completed"})
    with h5py.File(tmp_path / "run.h5", "r") as f:
        assert "frames/image" not in f
        assert f["frames/index"].shape == (1,)


def test_detach_time_of_a_lattice_run_becomes_the_first_frame_at_or_after_it(tmp_path):
    scene = make_scene(rerun=False, n_frames=8, detach_frame=50)  # the scene itself names no detach frame
    sink = _open(tmp_path, scene, has_truth=True)
    for i in range(1, 8):  # make_result: time_s = 2 i - 4 -> -2, 0, 2, 4, ...
        sink.write_result(make_result(i, truth={"mean_areal_hencky": 0.0, "detached": i >= 4}))
    sink.close({"reason": "completed", "truth_meta": {"detach_time_s": 3.5, "depin_time_s": [3.1, 3.5]}})
    h = read_h5(tmp_path / "run.h5")
    assert h["truth_attrs"]["detach_frame"] == 4
    assert json.loads(h["truth_attrs"]["truth_meta"])["depin_time_s"] == [3.1, 3.5]


def test_offline_arrays_are_written_once_with_units(tmp_path):
    sink = _open(tmp_path)
    for i in range(1, 4):
        sink.write_result(make_result(i))
    C = np.eye(3, dtype=np.float32)
    sink.write_offline({"correlation_matrix": C, "kurtosis_offline": np.array([1.0, np.nan, 2.0])})
    sink.write_offline({"correlation_matrix": 2 * C})  # a name already there is kept, counted
    sink.close({"reason": "completed"})
    h = read_h5(tmp_path / "run.h5")
    np.testing.assert_array_equal(h["offline"]["correlation_matrix"], C)
    assert np.isnan(h["offline"]["kurtosis_offline"][1]) and h["attrs"]["sink_counts"]["skipped_offline"] == 1
    with h5py.File(tmp_path / "run.h5", "r") as f:
        assert f["offline/correlation_matrix"].attrs["units"] == "1"


def test_the_writer_caches_a_few_chunks_per_dataset_not_every_chunk_written(tmp_path):
    # HDF5 2.0 caches 8191 chunks / 8 MiB per dataset by default: with one chunk per pair the writer kept every
    # pair in memory (the soak's growth). The sink's datasets hold at most 11 chunks and 1 MiB each.
    sink = _open(tmp_path)
    for i in range(4):
        sink.write_frame(make_frame(i))
        if i:
            sink.write_result(make_result(i))
    names = ["piv/u", "piv/valid", "frames/image", "frames/index", "metrics/hencky_areal", "maps/strain_xx"]
    for name in names:
        slots, nbytes, _ = sink._f[name].id.get_access_plist().get_chunk_cache()
        assert slots <= 11 and nbytes <= 2**20, (name, slots, nbytes)
    sink.close({"reason": "completed"})
    with h5py.File(tmp_path / "run.h5", "r") as f:  # the data are all there, cache or not
        assert f["piv/u"].shape[0] == 3 and f["frames/image"].shape[0] == 4
