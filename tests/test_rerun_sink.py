"""run.rrd: read back with rerun's own reader; frame counts, metric series, events, timelines, live server."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest
from rerun_bindings import check_for_rrd_footer

from gelstream.analysis.events import Event
from gelstream.errors import OutputExistsError
from gelstream.stream.sinks import open_sinks
from gelstream.stream.sinks.readback import read_rrd
from gelstream.stream.sinks.rerun_sink import (
    ARROW_SCALE,
    MAP_VIEWS,
    SERIES_VIEWS,
    blueprint,
    colormap,
    downsample,
    outline_strips,
)
from gelstream.tests.sink_helpers import expected_u, make_frame, make_result, make_scene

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
    assert rrd["image_shapes"]["/strain/strain_xx"] == [(3, 4)] * (N_FRAMES - 1)  # on the PIV grid, colour-mapped
    assert any("detachment at frame 5" in t for t in rrd["text"]["/events"])
    assert any("run stopped: completed" in t for t in rrd["text"]["/events"])
    for path in ("/camera/image", "/metrics/hencky_areal", "/events"):
        assert {"frame", "time_since_uncaging"} <= set(rrd["timelines"][path])
    assert rrd["n_blueprints"] == 1


def test_gel_mask_becomes_an_outline_on_the_logged_frames_grid(tmp_path):
    (sink,) = open_sinks(tmp_path, make_scene(hdf5=False, rerun_image_downsample=4), run_id="m", versions={},
                         overwrite=False, has_truth=False)  # fmt: skip
    sink.write_frame(make_frame(0))
    sink.write_frame(make_frame(1))
    mask = np.zeros((48, 64), bool)
    mask[8:40, 16:48] = True  # 32 x 32 px -> rows 2..9, cols 4..11 of the 12 x 16 logged image
    full = {"gel_mask": mask, "strain_xx": np.zeros((3, 4), np.float32)}
    sink.write_result(make_result(1, maps=full))
    sink.close({"reason": "completed"})
    rrd = read_rrd(tmp_path / "run.rrd")
    assert "/strain/gel_mask" not in rrd["image_shapes"]  # no black slab
    assert rrd["rows"]["/camera/image/gel_outline"] == 1
    assert rrd["image_shapes"]["/strain/strain_xx"] == [(3, 4)]


def test_outline_of_a_rectangle_is_its_pixel_centre_corners():
    mask = np.zeros((10, 12), np.uint8)
    mask[2:6, 3:9] = 1
    (strip,) = outline_strips(mask)
    assert np.array_equal(strip[0], strip[-1])  # closed
    corners = {tuple(p) for p in strip.tolist()}
    assert corners == {(3.5, 2.5), (8.5, 2.5), (8.5, 5.5), (3.5, 5.5)}
    assert outline_strips(np.zeros((4, 4), bool)) == []


def test_colormap_is_symmetric_white_at_zero_and_nan_transparent():
    rgba = colormap(np.array([[-0.02, 0.0, 0.02, np.nan, 0.5]]), 0.02)[0]
    assert tuple(rgba[1, :3]) == (247, 247, 247) and rgba[1, 3] > 0
    assert tuple(rgba[0, :3]) == (33, 102, 172)  # the range's ends: blue, red
    assert tuple(rgba[2, :3]) == (178, 24, 43)
    assert rgba[3, 3] == 0  # NaN: transparent
    assert tuple(rgba[4, :3]) == (178, 24, 43)  # beyond the range: the end colour
    mid = colormap(np.array([-0.01, 0.01]), 0.02)
    assert mid[0, 2] > mid[0, 0] and mid[1, 0] > mid[1, 2]  # bluish below zero, reddish above


def test_arrows_show_valid_vectors_scaled_and_rejected_ones_faint(tmp_path):
    (sink,) = open_sinks(tmp_path, make_scene(hdf5=False, rerun_image_downsample=2), run_id="a", versions={},
                         overwrite=False, has_truth=False)  # fmt: skip
    sink.write_frame(make_frame(0))
    sink.write_result(make_result(3))  # make_result: vector (0, 3 % 4) is rejected
    sink.close({"reason": "completed"})
    from rerun.chunk import RrdReader

    (chunk,) = [c for c in RrdReader(str(tmp_path / "run.rrd")).stream() if c.entity_path == "/camera/image/piv"]
    batch = chunk.to_record_batch()
    vectors = np.array(batch.column("Arrows2D:vectors").to_pylist()[0])
    colors = np.array(batch.column("Arrows2D:colors").to_pylist()[0], dtype=np.uint64)
    u = expected_u(3)
    np.testing.assert_allclose(vectors[:, 0], u.ravel() * ARROW_SCALE / 2, rtol=1e-6)
    alpha = colors & 0xFF
    assert (alpha == 255).sum() == u.size - 1 and alpha[3] < 128  # row-major: (0, 3) is the 4th vector


def test_blueprint_groups_series_by_kind_and_scale():
    bp = blueprint()
    views = {}

    def walk(node):
        for child in getattr(node, "contents", []):
            if hasattr(child, "origin"):
                views[str(child.name)] = child
            else:
                walk(child)

    walk(bp.root_container)
    frame = next(v for n, v in views.items() if n.startswith("frame"))
    assert f"×{ARROW_SCALE:g}" in str(frame.name)
    assert set(frame.contents) == {"camera/image", "camera/image/piv", "camera/image/gel_outline"}
    for name, metrics, _ in SERIES_VIEWS:
        v = views[name]
        assert {f"metrics/{m}" for m in metrics} <= set(v.contents)
    strain = views[SERIES_VIEWS[0][0]]
    assert "markers/**" in strain.contents and "metrics/gel_area_um2" not in strain.contents
    area = next(v for n, v in views.items() if n.startswith("gel area"))
    assert area.contents == ["metrics/gel_area_um2"]  # the gel area alone: never beside a strain
    order = views["order (1)"]
    assert {"metrics/q_abs", "metrics/cos2theta", "metrics/nematic_order", "metrics/nematic_order_noise_floor"} <= set(
        order.contents)  # fmt: skip
    grouped = {m for _, ms, _ in SERIES_VIEWS for m in ms}
    assert len(grouped) == sum(len(ms) for _, ms, _ in SERIES_VIEWS)  # each series in one view
    maps = [v for n, v in views.items() if v.contents and str(v.contents[0]).startswith("strain/")]
    assert [str(v.contents[0]).split("/")[1] for v in maps] == list(MAP_VIEWS)
    assert all("camera/image/gel_outline" in v.contents and " ±0." in str(v.name) for v in maps)
    assert any(str(v.origin) == "events" for v in views.values())
    assert any(str(v.origin) == "description" for v in views.values())


def test_a_run_is_tens_of_chunks_not_one_per_row(tmp_path):
    (sink,) = open_sinks(tmp_path, make_scene(hdf5=False, n_frames=40), run_id="c", versions={}, overwrite=False,
                         has_truth=False)  # fmt: skip
    for i in range(40):
        sink.write_frame(make_frame(i))
        if i:
            sink.write_result(make_result(i, metrics={"hencky_areal": -0.001 * i, "hencky_areal_cum": -0.001 * i}))
    sink.write_event(Event("detachment", 5, 6.0, 0.8, "left wall"))
    sink.close({"reason": "completed"})
    from rerun.chunk import RrdReader

    chunks = list(RrdReader(str(tmp_path / "run.rrd")).stream())
    per_entity: dict[str, int] = {}
    for c in chunks:
        per_entity[c.entity_path] = per_entity.get(c.entity_path, 0) + 1
    assert per_entity["/camera/image"] <= 2 and per_entity["/metrics/hencky_areal"] <= 2, per_entity
    assert len(chunks) < 40, per_entity  # one chunk per row would be > 40 x 8
    rrd = read_rrd(tmp_path / "run.rrd")
    assert rrd["scalars"]["/markers/detachment"] == pytest.approx({5: -0.005})  # on the strain curve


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


def test_chunks_written_in_small_batches_are_merged_at_close(tmp_path):
    """Rows are flushed every FLUSH_TICK_S (flat memory); at close `rerun rrd optimize` merges them per entity."""
    from rerun.chunk import RrdReader

    from gelstream.stream.sinks import rerun_sink

    sink = rerun_sink.RerunSink(tmp_path / "run.rrd", make_scene(hdf5=False), run_id="m", overwrite=False)
    n = 12
    for i in range(n):  # 3 flush ticks: 3 chunks per entity as written
        sink.write_frame(make_frame(i))
        time.sleep(3 * rerun_sink.FLUSH_TICK_S / n)
    sink.close({"reason": "completed"})
    assert sink.chunks_merged
    chunks = [c for c in RrdReader(str(tmp_path / "run.rrd")).stream() if c.entity_path == "/camera/image"]
    assert len(chunks) == 1 and chunks[0].num_rows == n
    assert read_rrd(tmp_path / "run.rrd")["rows"]["/camera/image"] == n
    assert sink.has_footer and check_for_rrd_footer(str(tmp_path / "run.rrd"))


def test_the_footer_is_written_at_close_not_kept_in_memory_while_it_runs(tmp_path, monkeypatch):
    """No footer while it runs (rerun keeps one manifest entry per chunk in memory for it); added at close.

    Above OPTIMIZE_MAX_BYTES the chunks stay as written and `add_footer` (rerun rrd migrate) writes the footer.
    """
    from gelstream.stream.sinks import rerun_sink

    monkeypatch.setattr(rerun_sink, "OPTIMIZE_MAX_BYTES", 1)  # every file is "large": no merge
    path = tmp_path / "run.rrd"
    sink = rerun_sink.RerunSink(path, make_scene(hdf5=False), run_id="f", overwrite=False)
    n = 6
    for i in range(n):
        sink.write_frame(make_frame(i))
    sink.rec.flush(timeout_sec=10.0)
    assert path.stat().st_size > 0 and not check_for_rrd_footer(str(path))
    sink.close({"reason": "completed"})
    assert not sink.chunks_merged and sink.has_footer and check_for_rrd_footer(str(path))
    assert read_rrd(path)["rows"]["/camera/image"] == n
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]  # no copy or backup left behind


def test_the_viewer_opens_at_the_latest_frame_not_replaying_from_the_first():
    panel = blueprint().time_panel
    assert panel.play_state == "following" and panel.timeline == "frame"


def test_legends_keep_the_default_lower_left_and_single_series_main_views_have_none():
    """A strain falls from 0 to the lower right: the default lower-left legend is over empty plot; one series: none."""
    from gelstream.stream.sinks.rerun_sink import MAIN_SERIES_VIEWS, SERIES_VIEWS, _series_view

    for k, (name, metrics, y_range) in enumerate(SERIES_VIEWS):
        main = k < MAIN_SERIES_VIEWS
        legend = _series_view(name, metrics, y_range, main=main).properties.get("PlotLegend")
        if main and len(metrics) == 1:
            assert legend.visible.as_arrow_array().to_pylist() == [False], name
        else:  # the viewer's default: visible, lower left (no corner property set)
            assert legend is None, name


def test_downsample_is_the_rounded_block_mean_for_every_integer_dtype():
    from gelstream.stream.sinks.rerun_sink import downsample

    rng = np.random.default_rng(3)
    for dtype in (np.uint16, np.uint8, np.int16):
        info = np.iinfo(dtype)
        for factor in (2, 3, 4, 15):
            img = rng.integers(info.min, info.max, (97, 133), endpoint=True).astype(dtype)
            img[:factor, :factor] = info.max  # the largest sums
            h, w = 97 // factor * factor, 133 // factor * factor
            mean = img[:h, :w].astype(np.float64).reshape(h // factor, factor, w // factor, factor).mean(axis=(1, 3))
            got = downsample(img, factor)
            assert got.dtype == dtype
            np.testing.assert_array_equal(got, np.rint(mean).astype(dtype))
