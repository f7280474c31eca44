"""The command line: one-line errors, no overwrite, replay of a real TIFF through the pipeline, stage commands."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import tifffile

from gelstream.stream.sinks.readback import read_h5
from gelstream.tests.stream_helpers import write_scene


def gelstream(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gelstream", *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def _one_error_line(proc: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert lines[0].startswith("gelstream: error: ")
    return lines[0]


def _texture_stack(n: int, shape=(96, 128), shift_px: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(4)
    big = rng.random((shape[0] + 8, shape[1] + 8 + n * 2))
    from scipy.ndimage import gaussian_filter

    big = gaussian_filter(big, 1.5)
    frames = [big[4:4 + shape[0], 4 + int(i * shift_px):4 + int(i * shift_px) + shape[1]] for i in range(n)]
    return (np.stack(frames) * 3000 + 500).astype(np.uint16)


def test_missing_scene_is_one_line_with_exit_2(tmp_path):
    proc = gelstream("run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2
    line = _one_error_line(proc)
    assert "nope.toml" in line and "does not exist" in line


def test_bad_option_values_name_the_option(tmp_path):
    scene = write_scene(tmp_path)
    line = _one_error_line(gelstream("run", str(scene), "--out", str(tmp_path / "o"), "--workers", "0"))
    assert "--workers=0" in line
    line = _one_error_line(gelstream("worker", "--scene", str(scene), "--endpoints", "work=x"))
    assert "--endpoints" in line


def test_existing_outputs_are_never_overwritten_without_overwrite(tmp_path):
    scene = write_scene(tmp_path)
    out = tmp_path / "o"
    out.mkdir()
    (out / "run.h5").write_bytes(b"precious")
    proc = gelstream("run", str(scene), "--out", str(out))
    assert proc.returncode == 2
    assert "already exists" in _one_error_line(proc) and "--overwrite" in proc.stderr
    assert (out / "run.h5").read_bytes() == b"precious"


def test_a_stage_failing_at_start_is_one_line_and_writes_no_output(tmp_path):
    scene = tmp_path / "s.toml"
    scene.write_text('interval_s = 1.0\n[source]\nkind = "tiff"\npath = "missing.tif"\n')
    proc = gelstream("run", str(scene), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2
    line = _one_error_line(proc)
    assert line.startswith("gelstream: error: source: ") and "missing.tif" in line and "does not exist" in line
    assert not (tmp_path / "o" / "run.h5").exists() and not (tmp_path / "o" / "run.rrd").exists()


def test_debug_shows_the_traceback(tmp_path):
    proc = gelstream("--debug", "run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o"))
    assert proc.returncode != 0 and "Traceback" in proc.stderr


def test_replay_without_interval_asks_for_one(tmp_path):
    path = tmp_path / "plain.tif"
    tifffile.imwrite(path, _texture_stack(4), photometric="minisblack")
    line = _one_error_line(gelstream("replay", str(path), "--out", str(tmp_path / "o")))
    assert "--interval-s" in line and "--scene" in line


def test_replay_of_a_missing_file_is_one_line(tmp_path):
    line = _one_error_line(gelstream("replay", str(tmp_path / "gone.tif"), "--out", str(tmp_path / "o")))
    assert "gone.tif" in line


def test_replay_of_an_imagej_tiff_end_to_end(tmp_path):
    """A shifted texture replayed at max speed: every frame recorded, interval from the metadata, u ~ +1 px."""
    path = tmp_path / "stack.tif"
    stack = _texture_stack(8)
    tifffile.imwrite(path, stack, imagej=True, metadata={"axes": "TYX", "finterval": 2.5})
    out = tmp_path / "o"
    proc = gelstream("replay", str(path), "--out", str(out), "--max-speed")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "frames recorded 8" in proc.stdout
    assert "replay stack.tif: 8/8 (100%) frames" in proc.stderr  # progress lines when stderr is not a tty
    h5 = read_h5(out / "run.h5")
    assert h5["frames"]["n_images"] == 8
    np.testing.assert_allclose(np.diff(h5["frames"]["time_s"]), 2.5)
    assert h5["attrs"]["scene"]["boundary"]["kind"] == "free"
    u = h5["piv"]["u"][:, 1:-1, 1:-1]
    # the texture moves left by 1 px per frame in the image (the window slides right): u = -1
    assert abs(np.nanmedian(u) + 1.0) < 0.1


def test_replay_survives_nan_and_blank_frames_and_counts_them(tmp_path):
    stack = _texture_stack(6).astype(np.float32)
    stack[2, 10:20, 10:20] = np.nan
    stack[4] = 700.0
    path = tmp_path / "bad.tif"
    tifffile.imwrite(path, stack, imagej=True, metadata={"axes": "TYX", "finterval": 1.0})
    proc = gelstream("replay", str(path), "--out", str(tmp_path / "o"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "flagged frames:" in proc.stdout
    h5 = read_h5(tmp_path / "o" / "run.h5")
    c = h5["attrs"]["run_stop"]["counts"]
    assert (c["source_nonfinite_frames"], c["source_blank_frames"]) == (1, 1)
    assert (c["nonfinite_pairs"], c["blank_pairs"]) == (2, 2)  # each bad frame is in two pairs
    assert c["frames_recorded"] == h5["frames"]["n_images"] == 6 and c["results"] == 5


def test_replay_of_a_single_frame_records_it_and_analyses_nothing(tmp_path):
    path = tmp_path / "one.tif"
    tifffile.imwrite(path, _texture_stack(1), imagej=True, metadata={"axes": "TYX", "finterval": 1.0})
    proc = gelstream("replay", str(path), "--out", str(tmp_path / "o"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    h5 = read_h5(tmp_path / "o" / "run.h5")
    assert h5["frames"]["n_images"] == 1 and len(h5["frames"]["index"]) == 0
    stop = h5["attrs"]["run_stop"]
    assert stop["reason"] == "completed"
    # the source ends before the worker has met it: the worker is stopped, not killed mid-handshake (which the
    # aggregator counted as bad input)
    log = (tmp_path / "o" / "run.log").read_text()
    assert "did not stop in time" not in log and "bad input" not in proc.stdout
    assert stop["counts"].get("bad_handshakes", 0) == 0 and stop["counts"].get("bad_messages", 0) == 0


@pytest.mark.parametrize("stage", ["source", "worker", "aggregator"])
def test_stage_commands_have_help(stage):
    proc = gelstream(stage, "--help")
    assert proc.returncode == 0 and "--endpoints" in proc.stdout
