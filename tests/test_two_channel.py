"""Two-channel recordings: the analysed channel, the uncaging channel's signal, t = 0 found from it."""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
import tifffile

from gelstream.acquisition import open_source, probe_tiff
from gelstream.acquisition.checks import robust_mean
from gelstream.acquisition.folder_watch import FolderWatchSource
from gelstream.acquisition.recording import write_recording
from gelstream.acquisition.tiff import TiffSource
from gelstream.errors import ConfigError, InputError
from gelstream.stream import messages as m
from gelstream.stream.aggregator import Aggregator
from gelstream.stream.scene import SyntheticSourceConfig, scene_from_dict
from gelstream.stream.sinks.readback import read_h5, read_rrd

SHAPE = (32, 40)


def _rec(tmp_path, *, uncaging_frame: int = 4, n: int = 10, name: str = "rec.tif", **kw: object):
    cfg = SyntheticSourceConfig(kind="synthetic", motion="pinned-detach", height_px=48, width_px=64, n_frames=n,
                                channels=2, uncaging_frame=uncaging_frame, detach_frame=max(uncaging_frame + 1, n - 3),
                                gel_width_px=56, gel_height_px=30, strain_rate_per_frame=0.02, seed=2, **kw)
    path = tmp_path / name
    write_recording(path, cfg, interval_s=20.0)
    return path, tifffile.imread(path)


def test_tiff_replay_yields_the_analysed_channel_and_the_uncaging_channels_signal(tmp_path):
    path, data = _rec(tmp_path)
    assert data.shape == (10, 2, 48, 64)
    frames = list(TiffSource(path, channel=0, uncaging_channel=1))
    assert all(np.array_equal(f.image, data[i, 0]) for i, f in enumerate(frames))
    sig = [f.uncaging_signal for f in frames]
    assert sig == pytest.approx([robust_mean(data[i, 1]) for i in range(10)])
    assert min(sig[4:]) > 1.15 * max(sig[:4])  # the step at the uncaging frame
    plain = list(TiffSource(path, channel=1))  # no uncaging channel: the analysed image's own signal
    assert plain[3].uncaging_signal == pytest.approx(robust_mean(data[3, 1]))
    assert probe_tiff(path, channel=0, uncaging_channel=1).shape == (48, 64)


def test_uncaging_channel_errors_name_the_key(tmp_path):
    path, _ = _rec(tmp_path)
    with pytest.raises(InputError, match=r"source\.uncaging_channel=5 is out of range for C=2"):
        TiffSource(path, channel=0, uncaging_channel=5)
    mono = tmp_path / "mono.tif"
    tifffile.imwrite(mono, np.zeros((3, 16, 16), np.uint16), imagej=True, metadata={"axes": "TYX"})
    with pytest.raises(InputError, match=r"uncaging_channel=1 but the file has no channel axis C"):
        probe_tiff(mono, uncaging_channel=1)
    with pytest.raises(ConfigError, match=r"uncaging_channel=0 is the analysed channel"):
        scene_from_dict({"source": {"kind": "tiff", "path": str(path), "channel": 0, "uncaging_channel": 0}})


def test_open_source_passes_both_channels_from_the_scene(tmp_path):
    path, data = _rec(tmp_path)
    scene = scene_from_dict({"source": {"kind": "tiff", "path": str(path), "channel": 0, "uncaging_channel": 1}})
    assert scene.uncaging_method() == "channel" and scene.uncaging_offset_s == 0.0
    f = list(open_source(scene))[6]
    assert np.array_equal(f.image, data[6, 0]) and f.uncaging_signal == pytest.approx(robust_mean(data[6, 1]))
    fixed = scene_from_dict({"source": {"kind": "tiff", "path": str(path), "channel": 0, "uncaging_channel": 1},
                             "uncaging_time_s": 40.0})
    assert fixed.uncaging_method() == "scene" and list(open_source(fixed))[2].time_s == 0.0


def test_folder_watch_takes_the_channels_of_each_file(tmp_path):
    _, data = _rec(tmp_path, n=5, uncaging_frame=2)
    watch = tmp_path / "watch"
    watch.mkdir()
    for i in range(5):
        tifffile.imwrite(watch / f"img{i}.tif", data[i], imagej=True, metadata={"axes": "CYX"})
    (watch / "STOP").touch()
    src = FolderWatchSource(watch, interval_s=20.0, settle_s=0.0, poll_s=0.01, timeout_s=5.0, channel=0,
                            uncaging_channel=1)
    t0 = time.monotonic()
    frames = list(src)
    assert time.monotonic() - t0 < 5.0 and len(frames) == 5
    assert all(np.array_equal(f.image, data[i, 0]) for i, f in enumerate(frames))
    assert [f.uncaging_signal for f in frames] == pytest.approx([robust_mean(data[i, 1]) for i in range(5)])


def test_a_folder_of_one_cyx_file_per_frame_replays_with_both_channels(tmp_path):
    _, data = _rec(tmp_path, n=4, uncaging_frame=2)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(4):
        tifffile.imwrite(folder / f"t{i}.tif", data[i], imagej=True, metadata={"axes": "CYX"})
    frames = list(TiffSource(folder, interval_s=20.0, channel=0, uncaging_channel=1))
    assert [np.array_equal(f.image, data[i, 0]) for i, f in enumerate(frames)] == [True] * 4
    assert frames[3].uncaging_signal == pytest.approx(robust_mean(data[3, 1]))
    with pytest.raises(InputError, match=r"axes CYX have C=2 and no time axis: set source\.channel \(0\.\.1\)"):
        TiffSource(folder, interval_s=20.0)  # which channel: asked, not guessed


# ---------------------------------------------------------------------------------- the aggregator's clock
def _feed(tmp_path, signal: list[float], *, detect: str = "auto", uncaging_time_s: float | None = None,
          rerun: bool = False, flash_at: int | None = None):
    """Run the aggregator in-process on frames carrying ``signal``; returns (read_h5, aggregator, run-stop)."""
    data = {"source": {"kind": "synthetic", "channels": 2, "n_frames": len(signal)}, "interval_s": 20.0,
            "outputs": {"rerun": rerun}, "uncaging_detect": detect}
    if uncaging_time_s is not None:
        data["uncaging_time_s"] = uncaging_time_s
    scene = scene_from_dict(data)
    agg = Aggregator(out_dir=tmp_path / "out", overwrite=False)
    agg.accept(m.decode(m.encode(m.RunStart(
        run_id="R", scene=scene.model_dump(mode="json"), versions={}, wall_time=0.0, shape=list(SHAPE),
        dtype="uint16", interval_s=20.0, n_frames=len(signal), has_truth=False))))
    rng = np.random.default_rng(0)
    grid = (3, 4)
    x, y = np.arange(4, dtype=np.float32) * 8 + 8, np.arange(3, dtype=np.float32) * 8 + 8
    t_src = -(uncaging_time_s or 0.0)
    for i, s in enumerate(signal):
        img = rng.integers(100, 4000, SHAPE, dtype=np.uint16)
        if i == flash_at:
            img = img * 4 + 30000  # the UV flash in the analysed image
        common = {"run_id": "R", "seq": i, "index": i, "time_s": 20.0 * i + t_src, "wall_time": time.time(),
                  "uncaging_signal": s}
        # wire v2: every frame from the source, then (after the first) the worker's field alone
        agg.accept(m.decode(m.encode(m.FrameHeader(**common, buffers=m.buffer_specs([("image", img)])), [img])))
        if i > 0:
            named = [("x", x), ("y", y), ("u", np.zeros(grid, np.float32)),
                     ("v", np.zeros(grid, np.float32)), ("valid", np.ones(grid, bool)),
                     ("quality", np.ones(grid, np.float32))]
            common.pop("uncaging_signal")
            parts = m.encode(m.ResultHeader(**common, worker="t", buffers=m.buffer_specs(named)), [a for _, a in named])
            agg.accept(m.decode(parts))
        agg.release()
    doc = agg.finish("completed")
    return read_h5(tmp_path / "out" / "run.h5"), agg, doc


def _steps(u: int, n: int = 12) -> list[float]:
    rng = np.random.default_rng(u)
    return [(900.0 if i >= u else 700.0) * 0.995**i + rng.normal(0, 1.0) for i in range(n)]


def test_t0_is_the_uncaging_step_in_the_middle_and_every_time_is_since_then(tmp_path):
    h5, agg, doc = _feed(tmp_path, _steps(5), rerun=True)
    unc = [e for e in h5["events"] if e["kind"] == "uncaging"]
    assert len(unc) == 1 and unc[0]["frame"] == 5 and unc[0]["time_s"] == 0.0 and unc[0]["confidence"] >= 0.5
    np.testing.assert_allclose(h5["frames"]["time_s"], 20.0 * (h5["frames"]["index"] - 5))  # earlier rows shifted
    np.testing.assert_allclose(h5["frames"]["uncaging_signal"], _steps(5))
    np.testing.assert_array_equal(h5["frames"]["uncaging_signal_index"], np.arange(12))
    assert doc["uncaging"]["found"] and doc["uncaging"]["frame"] == 5 and doc["uncaging"]["emitted_frame"] == 6
    assert agg.online.baseline_end_frame == 5
    assert agg.online.series()["time_s"][0] == pytest.approx(20.0 * (1 - 5))  # the analysis' own times too
    assert [e["kind"] for e in agg.events][:1] == ["uncaging"]
    rrd = read_rrd(tmp_path / "out" / "run.rrd")
    series = rrd["scalars"]["/metrics/uncaging_signal"]
    assert sorted(series) == list(range(12)) and series[7] == pytest.approx(_steps(5)[7])  # a series per frame
    assert any(t.startswith("uncaging at frame 5") for t in rrd["text"]["/events"])


@pytest.mark.parametrize("case", ["at_frame_0", "absent"])
def test_without_a_step_t0_stays_at_the_first_frame_and_the_summary_says_so(tmp_path, case):
    h5, agg, doc = _feed(tmp_path, _steps(0 if case == "at_frame_0" else 99))
    assert not [e for e in h5["events"] if e["kind"] == "uncaging"]
    np.testing.assert_allclose(h5["frames"]["time_s"], 20.0 * h5["frames"]["index"])
    assert doc["uncaging"]["found"] is False and doc["uncaging"]["method"] == "channel"
    note = doc["uncaging"]["note"]
    assert note == "no uncaging found (no step or flash in the uncaging channel): t = 0 at the first frame"
    assert agg.online.baseline_end_frame is None


def test_a_flash_marks_t0_when_the_scene_asks_and_a_scene_time_wins(tmp_path):
    h5, _, doc = _feed(tmp_path / "a", _steps(99, 10), detect="flash", flash_at=3)  # not in the uncaging channel
    assert doc["uncaging"]["frame"] == 3 and doc["uncaging"]["emitted_frame"] == 4
    np.testing.assert_allclose(h5["frames"]["time_s"], 20.0 * (h5["frames"]["index"] - 3))
    h5, _, doc = _feed(tmp_path / "b", _steps(5), uncaging_time_s=40.0)
    assert doc["uncaging"]["method"] == "scene" and not [e for e in h5["events"] if e["kind"] == "uncaging"]
    np.testing.assert_allclose(h5["frames"]["time_s"], 20.0 * h5["frames"]["index"] - 40.0)


# ---------------------------------------------------------------------------------- the command line
def _gelstream(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gelstream", *args], capture_output=True, text=True, timeout=180,
                          stdin=subprocess.DEVNULL)


def test_two_channel_replay_from_the_cli_without_a_scene(tmp_path):
    path, _ = _rec(tmp_path, n=10, uncaging_frame=4, flash_frames=[4], bleach_per_min=3.0)
    proc = _gelstream("replay", str(path), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2 and "--channel C" in proc.stderr  # which option picks the channel
    proc = _gelstream("replay", str(path), "--channel", "0", "--uncaging-channel", "1", "--out", str(tmp_path / "o"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "t = 0: uncaging found at frame 4" in proc.stdout
    h5 = read_h5(tmp_path / "o" / "run.h5")
    assert [e["frame"] for e in h5["events"] if e["kind"] == "uncaging"] == [4]
    np.testing.assert_allclose(h5["frames"]["time_s"], 20.0 * (h5["frames"]["index"] - 4))
    assert len(h5["frames"]["uncaging_signal"]) == 10


def test_two_channel_replay_from_the_cli_with_a_scene(tmp_path):
    path, _ = _rec(tmp_path, n=10, uncaging_frame=0)
    scene = tmp_path / "s.toml"
    scene.write_text('[source]\nkind = "tiff"\npath = "ignored.tif"\nchannel = 0\nuncaging_channel = 1\n'
                     '[outputs]\nrerun = false\n')
    proc = _gelstream("replay", str(path), "--scene", str(scene), "--out", str(tmp_path / "o"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "t = 0: no uncaging found (no step or flash in the uncaging channel)" in proc.stdout  # step at frame 0
    h5 = read_h5(tmp_path / "o" / "run.h5")
    assert h5["attrs"]["scene"]["source"]["channel"] == 0
    np.testing.assert_allclose(h5["frames"]["time_s"], 20.0 * h5["frames"]["index"])
