"""Frames deflated outside HDF5 (stream/sinks/frame_chunk.py) read back exactly through HDF5's filters and h5dump."""

from __future__ import annotations

import shutil
import subprocess
import zlib

import h5py
import numpy as np
import pytest

from gelstream.stream.sinks import open_sinks
from gelstream.stream.sinks.frame_chunk import deflated_chunk, direct_writable, shuffled, write_chunk
from gelstream.tests.sink_helpers import make_frame, make_scene

DTYPES = ["<u2", ">u2", "u1", "<f4", "<i4"]


def _frame(dtype: str, shape=(24, 40), seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        return rng.normal(100, 30, shape).astype(dtype)
    info = np.iinfo(np.dtype(dtype))
    return rng.integers(info.min, min(info.max, 4000), shape, endpoint=True).astype(dtype)


def _dataset(f: h5py.File, name: str, img: np.ndarray, **filters) -> h5py.Dataset:
    return f.create_dataset(name, (0, *img.shape), maxshape=(None, *img.shape), chunks=(1, *img.shape),
                            dtype=img.dtype, **filters)  # fmt: skip


@pytest.mark.parametrize("dtype", DTYPES)
def test_direct_chunks_read_back_exactly_and_hold_the_bytes_hdf5s_filters_store(tmp_path, dtype):
    frames = [_frame(dtype, seed=s) for s in range(3)]
    with h5py.File(tmp_path / "f.h5", "w") as f:
        ours = _dataset(f, "ours", frames[0], compression="gzip", compression_opts=1, shuffle=True)
        hdf5 = _dataset(f, "hdf5", frames[0], compression="gzip", compression_opts=1, shuffle=True)
        assert direct_writable(ours)
        for i, img in enumerate(frames):
            ours.resize(i + 1, axis=0)
            write_chunk(ours, i, deflated_chunk(img))
            hdf5.resize(i + 1, axis=0)
            hdf5[i] = img
    with h5py.File(tmp_path / "f.h5", "r") as f:
        for i, img in enumerate(frames):
            np.testing.assert_array_equal(f["ours"][i], img)  # decoded by HDF5's deflate + unshuffle
            mask, theirs = f["hdf5"].id.read_direct_chunk((i, 0, 0))
            assert mask == 0  # HDF5 applied both filters
            # the same bytes before deflate as HDF5's own shuffle filter made
            _, ours = f["ours"].id.read_direct_chunk((i, 0, 0))
            assert zlib.decompress(theirs) == shuffled(img) == zlib.decompress(ours)


def test_only_one_frame_per_chunk_through_shuffle_then_deflate_is_written_directly(tmp_path):
    img = _frame("<u2")
    with h5py.File(tmp_path / "f.h5", "w") as f:
        assert not direct_writable(_dataset(f, "lzf", img, compression="lzf", shuffle=True))
        assert not direct_writable(_dataset(f, "plain", img))
        assert not direct_writable(_dataset(f, "no_shuffle", img, compression="gzip"))
        two = f.create_dataset("two", (0, 2, *img.shape), maxshape=(None, 2, *img.shape), chunks=(1, 1, *img.shape),
                               dtype=img.dtype, compression="gzip", shuffle=True)  # fmt: skip
        assert not direct_writable(two)


def test_the_sink_writes_gzip_frames_directly_and_any_chunk_it_is_given(tmp_path):
    (sink,) = open_sinks(tmp_path, make_scene(rerun=False), run_id="run-1", versions={"gelstream": "0.1.0"},
                         overwrite=False, has_truth=False)  # fmt: skip
    frames = [make_frame(i) for i in range(3)]
    sink.write_frame(frames[0])
    sink.write_frame(frames[1], chunk=sink.frame_chunk(frames[1].image))  # made beforehand, as the aggregator does
    sink.write_frame(frames[2], flush=False)
    sink.close({"reason": "completed"})
    with h5py.File(tmp_path / "run.h5", "r") as f:
        ds = f["frames/image"]
        assert ds.compression == "gzip" and ds.compression_opts == 1 and ds.shuffle
        for i, fr in enumerate(frames):
            np.testing.assert_array_equal(ds[i], fr.image)
            mask, raw = ds.id.read_direct_chunk((i, 0, 0))
            assert mask == 0 and zlib.decompress(raw) == shuffled(np.asarray(fr.image, dtype=ds.dtype))


def test_frames_not_deflated_by_gzip_get_no_chunk_from_the_sink(tmp_path):
    for compression in ("none", "lzf"):
        scene = make_scene(rerun=False, frames_compression=compression)
        (sink,) = open_sinks(tmp_path / compression, scene, run_id="run-1", versions={"gelstream": "0.1.0"},
                             overwrite=False, has_truth=False)  # fmt: skip
        img = make_frame(0).image
        assert sink.frame_chunk(img) is None
        sink.write_frame(make_frame(0), chunk=b"not a chunk")  # ignored: the dataset's own filters run
        sink.close({"reason": "completed"})
        with h5py.File(tmp_path / compression / "run.h5", "r") as f:
            np.testing.assert_array_equal(f["frames/image"][0], img)


@pytest.mark.skipif(shutil.which("h5dump") is None, reason="h5dump not installed (apt-get install -y hdf5-tools)")
def test_h5dump_reads_the_directly_written_frames_exactly(tmp_path):
    frames = [_frame("<u2", shape=(16, 20), seed=s) for s in range(2)]
    with h5py.File(tmp_path / "f.h5", "w", libver=("v110", "v110")) as f:
        ds = _dataset(f, "image", frames[0], compression="gzip", compression_opts=1, shuffle=True)
        for i, img in enumerate(frames):
            ds.resize(i + 1, axis=0)
            write_chunk(ds, i, deflated_chunk(img))
    out = tmp_path / "image.bin"
    proc = subprocess.run(["h5dump", "-d", "/image", "-b", "LE", "-o", str(out), str(tmp_path / "f.h5")],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 0 and "error" not in proc.stderr.lower(), proc.stderr[-2000:]
    np.testing.assert_array_equal(np.fromfile(out, dtype="<u2").reshape(2, 16, 20), np.stack(frames))
