"""One run per output folder, refused at once; output problems are one line with exit 2.

Before: a second run on a busy --out was refused only ~10 s in and wrote into the first run's run.log; with
--overwrite it deleted the first run's files mid-run. An --out naming a file gave "internal error", rc 1.
"""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from gelstream.errors import ConfigError
from gelstream.stream.out_folder import OutputBusyError, OutputLock, prepare_out_dir
from gelstream.stream.sinks.readback import read_h5
from gelstream.tests.stream_helpers import stop, wait_for, write_scene


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gelstream", *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def test_the_lock_is_exclusive_across_processes_and_names_the_holder(tmp_path):
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from gelstream.stream.out_folder import OutputLock\n"
        f"lock = OutputLock({str(tmp_path)!r}).acquire(); print('held', flush=True); time.sleep(30)")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(OutputBusyError, match=f"pid {holder.pid}"):
            OutputLock(tmp_path).acquire()
    finally:
        stop(holder)
        holder.stdout.close()
    with OutputLock(tmp_path):  # the kernel released the dead holder's lock
        with pytest.raises(OutputBusyError):
            OutputLock(tmp_path).acquire()


@pytest.mark.parametrize("make, what", [
    (lambda p: p.write_text("x"), "is a file"),
    (lambda p: (p.parent / "f").write_text("x") or None, "part of that path is a file"),
])
def test_bad_out_folders_are_config_errors(tmp_path, make, what):
    target = tmp_path / "out"
    make(target)
    if what.startswith("part"):
        target = tmp_path / "f" / "sub"
    with pytest.raises(ConfigError, match=what):
        prepare_out_dir(target)


def test_out_naming_a_file_is_one_line_exit_2(tmp_path):
    scene = write_scene(tmp_path)
    (tmp_path / "o").write_text("precious")
    proc = _cli("run", str(scene), "--out", str(tmp_path / "o"))
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "is a file" in lines[0], proc.stderr
    assert (tmp_path / "o").read_text() == "precious"


def test_a_second_run_on_a_busy_folder_is_refused_at_once_even_with_overwrite(tmp_path):
    scene = write_scene(tmp_path, n_frames=30, pacing="realtime", interval_s=0.2, rerun=False)
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
    try:
        wait_for(lambda: (out / "run.log").exists() and "listening" in (out / "run.log").read_text(),
                 timeout_s=60, what="the first run to start")
        log_before = (out / "run.log").read_text()
        t0 = time.monotonic()
        second = _cli("run", str(scene), "--out", str(out), "--overwrite", timeout=60)
        took = time.monotonic() - t0
        assert second.returncode == 2, second.stderr
        assert "in use by a running gelstream run" in second.stderr and f"pid {first.pid}" in second.stderr
        assert took < 10, f"refused only after {took:.1f} s"
        assert (out / "run.log").read_text().startswith(log_before)  # nothing of the second run in it
        output, _ = first.communicate(timeout=120)
    finally:
        stop(first)
    assert first.returncode == 0, output
    doc = read_h5(out / "run.h5")["attrs"]["run_stop"]
    assert doc["reason"] == "completed" and doc["counts"]["frames_recorded"] == 30
