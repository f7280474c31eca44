"""run.rrd: read back with rerun's own reader; frame counts, metric series, events, timelines, live server."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
import pytest

from gelstream.analysis.events import Event
from gelstream.errors import OutputExistsError
from gelstream.stream.sinks import open_sinks
from gelstream.stream.sinks.readback import read_rrd
from gelstream.stream.sinks.rerun_sink import downsample
from gelstream.tests.sink_helpers import make_frame, make_result, make_scene

N_FRAMES = 7


def _write(tmp_path, scene, run_id="rrd-run"):
    (sink,) = open_sinks(tmp_path, scene, run_id=run_id, versions={}, overwrite=False, has_truth=False)
    for i in range(N_FRAMES):
        sink.write_frame(make_frame(i))
        if i:
            sink.write_result(make_result(i))
    sink.write_event(Event("detachment", 5, 6.0, 0.8, "left wall"))
    sink.close({"reason": "completed"})
    sink.close({"reason": "completed"})  # idempotent
    return sink


def test_recording_reads_back_with_counts_series_events_and_timelines(tmp_path):
    _write(tmp_path, make_scene(hdf5=False, rerun_image_downsample=2))
    assert not (tmp_path / "run.h5").exists()
    rrd = read_rrd(tmp_path / "run.rrd")
    assert rrd["recording_id"] == "rrd-run"
    assert rrd["rows"]["/camera/image"] == N_FRAMES
    assert rrd["rows"]["/camera/image/piv"] == N_FRAMES - 1
    assert rrd["image_shapes"]["/camera/image"] == [(24, 32)] * N_FRAMES  # 48 x 64 downsampled by 2
    pairs = range(1, N_FRAMES)
    assert rrd["scalars"]["/metrics/hencky_areal"] == pytest.approx({i: -0.001 * i for i in pairs})
    assert rrd["scalars"]["/metrics/q_abs"] == pytest.approx({i: 0.1 * i for i in pairs})
    assert rrd["time_since_uncaging_s"]["/metrics/hencky_areal"] == pytest.approx({i: 2.0 * i - 4.0 for i in pairs})
    assert rrd["rows"]["/strain/strain_xx"] == N_FRAMES - 1
    assert any("detachment at frame 5" in t for t in rrd["text"]["/events"])
    assert any("run stopped: completed" in t for t in rrd["text"]["/events"])
    for path in ("/camera/image", "/metrics/hencky_areal", "/events"):
        assert {"frame", "time_since_uncaging"} <= set(rrd["timelines"][path])
    assert rrd["n_blueprints"] == 1


def test_full_resolution_maps_are_downsampled_like_the_frame(tmp_path):
    (sink,) = open_sinks(tmp_path, make_scene(hdf5=False, rerun_image_downsample=4), run_id="m", versions={},
                         overwrite=False, has_truth=False)  # fmt: skip
    sink.write_frame(make_frame(0))
    sink.write_frame(make_frame(1))
    full = {"gel_mask": np.ones((48, 64), bool), "strain_xx": np.zeros((3, 4), np.float32)}
    sink.write_result(make_result(1, maps=full))
    sink.close({"reason": "completed"})
    shapes = read_rrd(tmp_path / "run.rrd")["image_shapes"]
    assert shapes["/strain/gel_mask"] == [(12, 16)]  # on the logged frame's grid
    assert shapes["/strain/strain_xx"] == [(3, 4)]  # PIV-grid maps as they are


def test_downsample_is_a_block_mean():
    img = np.random.default_rng(0).integers(0, 60000, (13, 10), dtype=np.uint16)
    ref = np.array([[img[3 * r : 3 * r + 3, 3 * c : 3 * c + 3].astype(np.float64).mean() for c in range(3)]
                    for r in range(4)])  # fmt: skip
    out = downsample(img, 3)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, np.rint(ref))
    np.testing.assert_allclose(downsample(img.astype(np.float64), 3), ref, rtol=1e-6)
    assert downsample(img, 1).shape == img.shape
    nan_img = np.ones((4, 4), np.float32)
    nan_img[0, 0] = np.nan
    out = downsample(nan_img, 2)
    assert np.isnan(out[0, 0]) and np.all(out.ravel()[1:] == 1.0)


def test_overwrite_is_refused_unless_asked(tmp_path):
    scene = make_scene(hdf5=False)
    _write(tmp_path, scene)
    size = (tmp_path / "run.rrd").stat().st_size
    with pytest.raises(OutputExistsError, match="--overwrite"):
        open_sinks(tmp_path, scene, run_id="x", versions={}, overwrite=False, has_truth=False)
    assert (tmp_path / "run.rrd").stat().st_size == size
    (sink,) = open_sinks(tmp_path, scene, run_id="second", versions={}, overwrite=True, has_truth=False)
    sink.close({"reason": "completed"})
    assert read_rrd(tmp_path / "run.rrd")["recording_id"] == "second"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening_addresses(port: int) -> set[str]:
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                found.add(addr)
    return found


def test_live_viewer_server_binds_loopback_only(tmp_path):
    port = _free_port()
    scene = make_scene(hdf5=False, rerun_serve=True, rerun_serve_port=port)
    (sink,) = open_sinks(tmp_path, scene, run_id="live", versions={}, overwrite=False, has_truth=False)
    try:
        sink.write_frame(make_frame(0))
        assert "127.0.0.1" in sink.server_uri
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass
        addrs = _listening_addresses(port)
        assert addrs == {"0100007F"}  # 127.0.0.1, not 0.0.0.0
    finally:
        sink.close({"reason": "completed"})
    assert read_rrd(tmp_path / "run.rrd")["rows"]["/camera/image"] == 1
