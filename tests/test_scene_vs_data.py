"""Scenes are checked against the data: an ROI or a wall outside the frame, a non-finite or absurd number.

Before: an ROI outside the frame ran to rc 0 with an empty grid; walls outside the frame gave no warning and
the detachment could never fire; ``uncaging_time_s = -1e300`` crashed the aggregator with OverflowError.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from gelstream.errors import ConfigError
from gelstream.stream.scene import check_scene_fits_frame, scene_from_dict
from gelstream.tests.stream_helpers import write_scene


def _run(scene_path, out) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gelstream", "run", str(scene_path), "--out", str(out)],
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


def _one_line(proc: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def _scene(**top) -> dict:
    base = {"interval_s": 1.0, "source": {"kind": "synthetic", "height_px": 96, "width_px": 128}}
    base.update(top)
    return base


@pytest.mark.parametrize("roi, key", [
    ({"x0_px": 0, "x1_px": 400}, "roi.x1_px=400"),
    ({"y0_px": 0, "y1_px": 97}, "roi.y1_px=97"),
    ({"x0_px": 130}, "roi.x0_px=130"),
    ({"x0_px": 50, "x1_px": 50}, "roi.x0_px=50"),
])
def test_an_roi_outside_the_frame_names_the_key(roi, key):
    scene = scene_from_dict(_scene(roi=roi))
    with pytest.raises(ConfigError, match=key.replace("=", "=").replace(".", r"\.")) as err:
        check_scene_fits_frame(scene, (96, 128))
    assert "128 px wide" in str(err.value)


@pytest.mark.parametrize("walls, key", [((16, 300), "right_wall_px=300"), ((-4, 100), "left_wall_px=-4")])
def test_walls_outside_the_frame_name_the_key(walls, key):
    scene = scene_from_dict(_scene(boundary={"kind": "pinned", "left_wall_px": walls[0], "right_wall_px": walls[1]}))
    with pytest.raises(ConfigError, match=key):
        check_scene_fits_frame(scene, (96, 128))


def test_a_scene_that_fits_passes():
    scene = scene_from_dict(_scene(roi={"x0_px": 8, "x1_px": 120, "y1_px": 96},
                                   boundary={"kind": "pinned", "left_wall_px": 0, "right_wall_px": 127}))
    check_scene_fits_frame(scene, (96, 128))


@pytest.mark.parametrize("top, key", [
    ({"uncaging_time_s": -1e300}, "uncaging_time_s"),
    ({"uncaging_time_s": float("nan")}, "uncaging_time_s"),
    ({"pixel_size_um": float("inf")}, "pixel_size_um"),
])
def test_numbers_must_be_finite_and_in_range(top, key):
    with pytest.raises(ConfigError, match=key):
        scene_from_dict(_scene(**top))


def test_the_cli_refuses_walls_outside_the_frame_with_one_line_and_no_output(tmp_path):
    path = write_scene(tmp_path, width=128, height=96)
    text = path.read_text().replace('[boundary]\nkind = "free"',
                                    '[boundary]\nkind = "pinned"\nleft_wall_px = 8\nright_wall_px = 500')
    path.write_text(text)
    out = tmp_path / "out"
    line = _one_line(_run(path, out))
    assert line.startswith("gelstream: error: source: boundary.right_wall_px=500")
    assert not (out / "run.h5").exists()


def test_the_cli_refuses_an_absurd_uncaging_time_with_one_line(tmp_path):
    path = write_scene(tmp_path)
    path.write_text(path.read_text().replace("uncaging_time_s = 0.0", "uncaging_time_s = -1e300"))
    line = _one_line(_run(path, tmp_path / "out"))
    assert "uncaging_time_s" in line


def test_waits_for_the_source_follow_a_folder_watchs_timeout():
    """Before: workers and the aggregator gave up after a fixed 120 s whatever the folder watch's timeout_s said."""
    watch = scene_from_dict({"interval_s": 1.0, "source": {"kind": "folder_watch", "path": "x", "timeout_s": 600},
                             "stream": {"peer_timeout_s": 5}})
    assert watch.first_contact_s() >= 600 + 10
    other = scene_from_dict(_scene())
    assert other.first_contact_s() < watch.first_contact_s()


def test_the_pipeline_gives_its_stages_the_scenes_wait(tmp_path):
    import re
    import time
    from pathlib import Path

    from gelstream.tests.stream_helpers import stop, wait_for

    watch = tmp_path / "incoming"
    watch.mkdir()
    scene = tmp_path / "watch.toml"
    scene.write_text(f'interval_s = 1.0\n[source]\nkind = "folder_watch"\npath = "{watch}"\ntimeout_s = 400\n'
                     '[outputs]\nrerun = false\n')
    out = tmp_path / "out"
    from gelstream.stream.stage_fork import START_ENV

    # spawned stages, whose command lines /proc shows (a forked stage gets the same argv from the same code)
    env = {**os.environ, START_ENV: "spawn"}
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
                            env=env)
    try:
        log = out / "run.log"
        wait_for(lambda: log.exists() and "started worker-0 pid" in log.read_text(), timeout_s=60, what="stages")
        waits = {}
        for name in ("aggregator", "worker-0"):
            pid = int(re.search(rf"started {name} pid (\d+)", log.read_text()).group(1))
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            waits[name] = float(cmd[cmd.index(b"--first-contact-s") + 1])
        assert all(w >= 400 for w in waits.values()), waits
        (watch / "STOP").write_text("")
        time.sleep(0.2)
    finally:
        stop(proc)
        proc.stdout.close()
