"""TIFF replay: layouts, metadata intervals, natural order, memory mapping, pacing, bad input."""

from __future__ import annotations

import io
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np
import pytest
import tifffile

from gelstream.acquisition import open_source, probe_tiff
from gelstream.acquisition.tiff import TiffSource
from gelstream.errors import InputError
from gelstream.stream.scene import scene_from_dict


def _stack(n: int = 6, shape: tuple[int, int] = (12, 16), seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(100, 4000, (n, *shape), dtype=np.uint16)


def _imwrite(path: Path, data: np.ndarray, **kwargs: object) -> None:
    """tifffile.imwrite, mono unless told: 3- or 4-frame stacks would otherwise be stored as RGB."""
    kwargs.setdefault("photometric", "minisblack")
    tifffile.imwrite(path, data, **kwargs)


def _frames(src: TiffSource) -> np.ndarray:
    return np.stack([np.array(f.image) for f in src])


def _one_line_error(excinfo: pytest.ExceptionInfo[InputError], path: Path, *words: str) -> None:
    msg = str(excinfo.value)
    assert "\n" not in msg
    assert str(path) in msg
    for w in words:
        assert w in msg, msg


def test_multipage_tiff_is_read_frame_by_frame_and_timed_from_scene(tmp_path):
    data = _stack(8)
    p = tmp_path / "stack.tif"
    _imwrite(p, data)
    src = TiffSource(p, interval_s=0.5, uncaging_time_s=1.0)
    assert (src.shape, src.dtype, src.n_frames, src.interval_s) == ((12, 16), np.uint16, 8, 0.5)
    frames = list(src)
    assert frames[0].image.base is None or frames[0].image.base.nbytes == frames[0].image.nbytes  # one frame read
    np.testing.assert_array_equal(np.stack(frames_img := [f.image for f in frames]), data)
    assert len(frames_img) == 8
    assert [f.index for f in frames] == list(range(8))
    np.testing.assert_allclose([f.time_s for f in frames], np.arange(8) * 0.5 - 1.0)


def test_big_endian_file_yields_native_frames(tmp_path):
    data = _stack(4, seed=7)
    p = tmp_path / "be.tif"
    _imwrite(p, data, byteorder=">")
    src = TiffSource(p, interval_s=1.0)
    frames = [f.image for f in src]
    assert all(img.dtype == np.dtype("uint16") and img.dtype.isnative for img in frames)
    assert src.dtype == np.uint16
    np.testing.assert_array_equal(np.stack(frames), data)


def test_no_interval_anywhere_is_an_error_naming_the_fix(tmp_path):
    p = tmp_path / "stack.tif"
    _imwrite(p, _stack(3))
    with pytest.raises(InputError) as ei:
        TiffSource(p)
    _one_line_error(ei, p, "interval_s")


@pytest.mark.parametrize(("finterval", "tunit", "expected_s"), [(2.5, None, 2.5), (0.5, "min", 30.0)])
def test_imagej_interval_from_metadata_wins(tmp_path, finterval, tunit, expected_s):
    data = _stack(5)
    p = tmp_path / "ij.tif"
    meta = {"axes": "TYX", "finterval": finterval}
    if tunit:
        meta["tunit"] = tunit
    _imwrite(p, data, imagej=True, metadata=meta)
    assert probe_tiff(p).interval_s == pytest.approx(expected_s)
    src = TiffSource(p, interval_s=99.0)  # the file's own interval is used
    assert src.interval_s == pytest.approx(expected_s)
    np.testing.assert_array_equal(_frames(src), data)


def test_imagej_hyperstack_channels_need_a_choice(tmp_path):
    data = np.random.default_rng(1).integers(0, 1000, (4, 3, 10, 11), dtype=np.uint16)
    p = tmp_path / "hyper.tif"
    _imwrite(p, data, imagej=True, metadata={"axes": "TCYX", "finterval": 1.0})
    with pytest.raises(InputError) as ei:
        TiffSource(p)
    _one_line_error(ei, p, "C=3", "source.channel")
    src = TiffSource(p, channel=2)
    np.testing.assert_array_equal(_frames(src), data[:, 2])
    with pytest.raises(InputError) as ei:
        TiffSource(p, channel=3)
    _one_line_error(ei, p, "out of range")


def test_imagej_z_stack_over_time_needs_a_slice(tmp_path):
    data = np.random.default_rng(2).integers(0, 1000, (3, 2, 8, 9), dtype=np.uint16)
    p = tmp_path / "tz.tif"
    _imwrite(p, data, imagej=True, metadata={"axes": "TZYX", "finterval": 1.0})
    with pytest.raises(InputError) as ei:
        TiffSource(p)
    _one_line_error(ei, p, "Z=2", "source.z_index")
    np.testing.assert_array_equal(_frames(TiffSource(p, z_index=1)), data[:, 1])


def test_stack_without_time_axis_names_time_axis_option(tmp_path):
    data = _stack(5)
    p = tmp_path / "slices.tif"
    _imwrite(p, data, imagej=True, metadata={"axes": "ZYX"})
    with pytest.raises(InputError) as ei:
        TiffSource(p, interval_s=1.0)
    _one_line_error(ei, p, "time_axis")
    np.testing.assert_array_equal(_frames(TiffSource(p, interval_s=1.0, time_axis="Z")), data)


def test_ome_tiff_compressed_pages_and_time_increment(tmp_path):
    data = _stack(6, seed=3)
    p = tmp_path / "movie.ome.tif"
    _imwrite(
        p, data, ome=True, compression="zlib", metadata={"axes": "TYX", "TimeIncrement": 3.0, "TimeIncrementUnit": "s"}
    )
    info = probe_tiff(p)
    assert (info.shape, info.n_frames, info.interval_s) == ((12, 16), 6, 3.0)
    src = TiffSource(p)
    assert src._layouts[0].contiguous is False  # compressed: read page by page
    np.testing.assert_array_equal(_frames(src), data)


def test_ome_tiff_interval_from_plane_delta_t(tmp_path):
    data = _stack(4, seed=4)
    p = tmp_path / "dt.ome.tif"
    planes = {"DeltaT": [0.0, 0.25, 0.5, 0.75], "DeltaTUnit": ["s"] * 4, "TheT": [0, 1, 2, 3]}
    _imwrite(p, data, ome=True, metadata={"axes": "TYX", "Plane": planes})
    assert probe_tiff(p).interval_s == pytest.approx(0.25)


def test_ome_tiff_irregular_plane_times_are_the_frame_times(tmp_path):
    data = _stack(4, seed=11)
    p = tmp_path / "irregular.ome.tif"
    planes = {"DeltaT": [10.0, 12.0, 15.0, 16.0], "DeltaTUnit": ["s"] * 4, "TheT": [0, 1, 2, 3]}
    tifffile.imwrite(p, data, ome=True, photometric="minisblack", metadata={"axes": "TYX", "Plane": planes})
    frames = list(TiffSource(p, uncaging_time_s=3.0))
    assert [f.time_s for f in frames] == [-3.0, -1.0, 2.0, 3.0]


def test_folder_in_natural_order(tmp_path):
    for i in (10, 2, 1, 11, 3, 9):
        _imwrite(tmp_path / f"frame{i}.tif", np.full((5, 7), i, np.uint16))
    (tmp_path / "notes.txt").write_text("not a frame")
    src = TiffSource(tmp_path, interval_s=1.0)
    assert src.n_frames == 6
    assert [int(f.image[0, 0]) for f in src] == [1, 2, 3, 9, 10, 11]


def test_folder_with_mixed_shapes_names_the_odd_file(tmp_path):
    _imwrite(tmp_path / "a1.tif", np.zeros((5, 7), np.uint16))
    _imwrite(tmp_path / "a2.tif", np.zeros((5, 8), np.uint16))
    with pytest.raises(InputError) as ei:
        TiffSource(tmp_path, interval_s=1.0)
    _one_line_error(ei, tmp_path / "a2.tif", "(5, 8)", "one shape")


def test_pages_with_mixed_shapes(tmp_path):
    p = tmp_path / "mixed.tif"
    with tifffile.TiffWriter(p) as w:
        w.write(np.zeros((4, 6), np.uint16))
        w.write(np.zeros((4, 7), np.uint16))
    with pytest.raises(InputError) as ei:
        probe_tiff(p)
    _one_line_error(ei, p, "mixed shapes")


def test_page_by_page_writer_one_series_per_frame(tmp_path):
    data = _stack(5, seed=8)
    p = tmp_path / "live.tif"
    with tifffile.TiffWriter(p) as w:  # what an acquisition loop calling write() per frame leaves
        for frame in data:
            w.write(frame, photometric="minisblack")
    with tifffile.TiffFile(p) as tif:
        assert len(tif.series) == 5
    info = probe_tiff(p)
    assert (info.n_frames, info.shape) == (5, (12, 16))
    np.testing.assert_array_equal(_frames(TiffSource(p, interval_s=1.0)), data)


def test_folder_of_stacks_is_concatenated(tmp_path):
    data = _stack(6, seed=9)
    _imwrite(tmp_path / "part2.tif", data[3:])
    _imwrite(tmp_path / "part1.tif", data[:3])
    src = TiffSource(tmp_path, interval_s=1.0)
    assert src.n_frames == 6
    np.testing.assert_array_equal(_frames(src), data)


def test_pages_with_mixed_dtypes(tmp_path):
    p = tmp_path / "mixed_dtype.tif"
    with tifffile.TiffWriter(p) as w:
        w.write(np.zeros((4, 6), np.uint16), photometric="minisblack")
        w.write(np.zeros((4, 6), np.float32), photometric="minisblack")
    with pytest.raises(InputError) as ei:
        probe_tiff(p)
    _one_line_error(ei, p, "mixed dtypes")


def test_missing_and_empty_folder(tmp_path):
    with pytest.raises(InputError) as ei:
        probe_tiff(tmp_path / "nope.tif")
    _one_line_error(ei, tmp_path / "nope.tif", "does not exist")
    with pytest.raises(InputError) as ei:
        probe_tiff(tmp_path)
    _one_line_error(ei, tmp_path, "no .tif")


def test_unreadable_file(tmp_path):
    p = tmp_path / "garbage.tif"
    p.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(InputError) as ei:
        probe_tiff(p)
    _one_line_error(ei, p, "not a readable TIFF")


def _probe_error_as_nobody(path, conn):
    os.setuid(65534)  # root reads any file: drop to 'nobody' in this child only
    try:
        probe_tiff(path)
        conn.send(None)
    except InputError as err:
        conn.send(str(err))


def test_file_without_read_permission(tmp_path):
    p = tmp_path / "locked.tif"
    _imwrite(p, _stack(2))
    p.chmod(0)
    if os.geteuid() != 0:
        with pytest.raises(InputError) as ei:
            probe_tiff(p)
        _one_line_error(ei, p, "permission")
        return
    ctx = multiprocessing.get_context("fork")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_probe_error_as_nobody, args=(p, child))
    proc.start()
    proc.join(timeout=30)
    assert proc.exitcode == 0
    msg = parent.recv()
    assert msg is not None and str(p) in msg and "permission" in msg.lower() and "\n" not in msg


def test_truncated_uncompressed_tiff_replays_every_readable_frame(tmp_path):
    p = tmp_path / "cut.tif"
    data = _stack(10, shape=(64, 64))
    _imwrite(p, data)
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    src = TiffSource(p, interval_s=1.0)
    assert src.n_promised == 10 and 3 <= src.n_frames < 10
    frames = _frames(src)
    np.testing.assert_array_equal(frames, data[: len(frames)])
    assert src.truncated == {"promised": 10, "read": len(frames)}


def test_truncated_compressed_tiff_replays_every_readable_frame(tmp_path):
    p = tmp_path / "cutz.tif"
    data = np.random.default_rng(5).integers(0, 65535, (6, 64, 64), dtype=np.uint16)
    buf = io.BytesIO()
    with tifffile.TiffWriter(buf) as w:  # IFDs first, so the cut removes pixel data, not the page list
        for frame in data:
            w.write(frame, compression="zlib", contiguous=False)
    raw = buf.getvalue()
    p.write_bytes(raw[: int(len(raw) * 0.6)])
    src = TiffSource(p, interval_s=1.0)
    frames = _frames(src)
    assert 1 <= len(frames) < 6
    np.testing.assert_array_equal(frames, data[: len(frames)])
    # pages written one by one declare no total: what is promised is the pages whose entries survived
    assert src.truncated["read"] == len(frames) < src.truncated["promised"] <= 6


def test_truncated_imagej_hyperstack_is_not_read_as_one_frame(tmp_path):
    """tifffile collapses a cut ImageJ file to its first page; the metadata still say how many there were."""
    p = tmp_path / "cut_ij.tif"
    data = _stack(40, shape=(32, 48), seed=3)
    tifffile.imwrite(p, np.stack([data, data // 2], 1), imagej=True, metadata={"axes": "TCYX", "finterval": 20.0})
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    src = TiffSource(p, channel=0, uncaging_channel=1)
    assert src.n_promised == 40 and 15 <= src.n_frames < 40
    frames = list(src)
    np.testing.assert_array_equal(np.stack([f.image for f in frames]), data[: len(frames)])
    assert src.truncated["promised"] == 40 and src.truncated["read"] == len(frames) >= 15


def test_a_file_cut_during_the_replay_ends_the_replay_without_sigbus(tmp_path):
    p = tmp_path / "shrinks.tif"
    data = _stack(10, shape=(64, 64), seed=2)
    _imwrite(p, data)
    src = TiffSource(p, interval_s=1.0)
    got = []
    for frame in src:
        got.append(np.array(frame.image))
        if len(got) == 3:
            os.truncate(p, p.stat().st_size * 4 // 10)
    assert 3 <= len(got) < 10
    np.testing.assert_array_equal(np.stack(got), data[: len(got)])
    assert src.truncated == {"promised": 10, "read": len(got)}


def _with_declared_size(path: Path, width: int, height: int) -> None:
    """Patch ImageWidth/ImageLength of a little-endian classic TIFF's first IFD to LONG values."""
    import struct

    raw = bytearray(path.read_bytes())
    ifd = struct.unpack_from("<I", raw, 4)[0]
    n = struct.unpack_from("<H", raw, ifd)[0]
    for i in range(n):
        at = ifd + 2 + 12 * i
        tag = struct.unpack_from("<H", raw, at)[0]
        if tag in (256, 257):
            struct.pack_into("<HHII", raw, at, tag, 4, 1, width if tag == 256 else height)
    path.write_bytes(bytes(raw))


def test_a_tiny_file_declaring_huge_frames_is_refused_before_any_allocation(tmp_path):
    p = tmp_path / "bomb.tif"
    tifffile.imwrite(p, np.zeros((16, 16), np.uint16), compression="zlib")
    _with_declared_size(p, 100_000, 100_000)
    assert p.stat().st_size < 2000
    with pytest.raises(InputError) as ei:
        TiffSource(p, interval_s=1.0)
    _one_line_error(ei, p, "max_frame_px=16384", "100000 x 100000")
    with pytest.raises(InputError, match="max_frame_px=64"):
        TiffSource(tmp_path / "bomb.tif", interval_s=1.0, max_frame_px=64)


def test_unsupported_dtype_and_rgb(tmp_path):
    pc = tmp_path / "complex.tif"
    _imwrite(pc, np.ones((3, 8, 8), np.complex64))
    with pytest.raises(InputError) as ei:
        probe_tiff(pc)
    _one_line_error(ei, pc, "complex64", "not supported")
    prgb = tmp_path / "rgb.tif"
    _imwrite(prgb, np.zeros((3, 8, 9, 3), np.uint8), photometric="rgb")
    with pytest.raises(InputError) as ei:
        probe_tiff(prgb)
    _one_line_error(ei, prgb, "RGB", "mono")


def test_a_three_or_four_frame_stack_saved_as_planar_colour_says_how_to_save_it(tmp_path):
    """tifffile.imwrite of a (4, rows, cols) uint16 stack, untold, stores one page of 4 planar samples."""
    import tifffile

    path = tmp_path / "four.tif"
    tifffile.imwrite(path, np.zeros((4, 8, 9), np.uint16), planarconfig="separate", photometric="rgb",
                     extrasamples=["unassalpha"])
    with tifffile.TiffFile(path) as tif:
        assert tif.series[0].axes == "SYX"  # what a user's untold imwrite gives
    with pytest.raises(InputError) as ei:
        probe_tiff(path)
    _one_line_error(ei, path, "4 planar colour samples", "photometric='minisblack'")


def test_nan_inf_and_blank_frames_are_yielded_and_counted(tmp_path):
    data = np.random.default_rng(6).random((5, 8, 8)).astype(np.float32)
    data[1, 2, 3] = np.nan
    data[2, 0, 0] = np.inf
    data[3] = 7.0  # constant: no contrast
    p = tmp_path / "bad_pixels.tif"
    _imwrite(p, data)
    src = TiffSource(p, interval_s=1.0)
    frames = list(src)
    assert len(frames) == 5
    assert np.isnan(frames[1].image[2, 3]) and np.isinf(frames[2].image[0, 0])
    assert src.counts == {"frames": 5, "nonfinite_frames": 2, "blank_frames": 1}


def test_max_pacing_reads_only_what_is_consumed(tmp_path):
    p = tmp_path / "s.tif"
    _imwrite(p, _stack(50))
    src = TiffSource(p, interval_s=10.0, pacing="max")
    it = iter(src)
    t0 = time.monotonic()
    next(it)
    next(it)
    assert src.counts["frames"] == 2  # the generator waits for the consumer: backpressure, nothing dropped
    assert time.monotonic() - t0 < 5.0  # and never waits for the 10 s interval


def test_realtime_and_speed_pacing(tmp_path):
    p = tmp_path / "s.tif"
    _imwrite(p, _stack(5))
    t0 = time.monotonic()
    assert len(list(TiffSource(p, interval_s=0.08, pacing="realtime"))) == 5
    realtime = time.monotonic() - t0
    t0 = time.monotonic()
    assert len(list(TiffSource(p, interval_s=0.08, pacing="speed", speed=8.0))) == 5
    fast = time.monotonic() - t0
    assert realtime >= 4 * 0.08 * 0.95
    assert fast >= 4 * 0.01 * 0.95
    assert fast < realtime


def test_open_source_from_scene_and_speed_override(tmp_path):
    data = _stack(4)
    p = tmp_path / "s.tif"
    _imwrite(p, data, imagej=True, metadata={"axes": "TYX", "finterval": 2.0})
    scene = scene_from_dict({"source": {"kind": "tiff", "path": str(p)}, "uncaging_time_s": 2.0})
    src = open_source(scene, speed=1000.0)
    assert src._pacer.mode == "speed" and src._pacer.period_s == pytest.approx(0.002)
    frames = list(src)
    np.testing.assert_array_equal(np.stack([f.image for f in frames]), data)
    assert [f.time_s for f in frames] == [-2.0, 0.0, 2.0, 4.0]
    with pytest.raises(InputError):
        open_source(scene_from_dict({"source": {"kind": "tiff", "path": str(tmp_path / "missing.tif")}}))


def test_scene_axis_choices_reach_the_source(tmp_path):
    data = np.random.default_rng(10).integers(0, 1000, (3, 2, 6, 7), dtype=np.uint16)
    p = tmp_path / "tc.tif"
    _imwrite(p, data, imagej=True, metadata={"axes": "TCYX", "finterval": 1.0})
    scene = scene_from_dict({"source": {"kind": "tiff", "path": str(p), "channel": 1}})
    np.testing.assert_array_equal(np.stack([f.image for f in open_source(scene)]), data[:, 1])
    scene = scene_from_dict({"source": {"kind": "tiff", "path": str(p), "time_axis": "C"}})
    with pytest.raises(InputError, match="T=3 besides time C"):
        open_source(scene)
