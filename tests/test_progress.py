"""Progress from the command's start: phases before the first analysed frame, on a terminal and off one."""

from __future__ import annotations

import io
import subprocess
import sys

from gelstream.stream.pipeline import Progress
from gelstream.tests.stream_helpers import write_scene


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_bar_shows_every_phase_from_the_start_on_a_terminal(monkeypatch):
    term = _Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    p = Progress(enabled=True, label="demo")
    p.phase("starting stages")
    assert "demo" in term.getvalue() and "starting stages" in term.getvalue()  # a bar at once, before any frame
    p.phase("waiting for the source")
    p.tick()
    p.update(4, 10)
    p.phase("closing files")
    p.close()
    text = term.getvalue()
    order = [text.index(w) for w in ("starting stages", "waiting for the source", "analysing", "closing files")]
    assert order == sorted(order)
    assert "5/10" in text
    assert p.phases == ["starting stages", "waiting for the source", "analysing", "closing files"]


def test_off_a_terminal_each_phase_is_a_line_on_stdout_before_the_frames(tmp_path):
    scene = write_scene(tmp_path, n_frames=6, rerun=False)
    proc = subprocess.run([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    phases = [next(i for i, ln in enumerate(lines) if w in ln)
              for w in ("starting stages", "waiting for the source", "analysing", "closing files")]  # fmt: skip
    assert phases == sorted(phases) and phases[0] == 0
    assert "frames" in proc.stderr  # the frame counts, as before
