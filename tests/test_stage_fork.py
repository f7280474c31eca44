"""Local stages forked from the supervisor (stream/stage_fork.py): same runs, same logs, own sessions, reaped."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import pytest

from gelstream.stream.sinks.readback import read_h5
from gelstream.stream.stage_fork import START_ENV
from gelstream.tests.stream_helpers import pid_alive, write_scene


def _run(tmp_path, start: str | None) -> tuple[subprocess.CompletedProcess, str]:
    scene = write_scene(tmp_path, n_frames=6, rerun=False)
    env = {k: v for k, v in os.environ.items() if k != START_ENV}
    if start is not None:
        env[START_ENV] = start
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out), "--no-progress",
                           "--workers", "2"], capture_output=True, text=True, timeout=180, env=env,
                          stdin=subprocess.DEVNULL)  # fmt: skip
    return proc, (out / "run.log").read_text()


@pytest.mark.parametrize("start", [None, "spawn"])
def test_a_run_forks_its_stages_by_default_and_spawns_them_when_asked(tmp_path, start):
    proc, log = _run(tmp_path, start)
    assert proc.returncode == 0, proc.stderr[-3000:]
    how = "spawned" if start == "spawn" else "forked"
    started = re.findall(r"\[pipeline\] started (\S+) pid (\d+) \((\w+)\)", log)
    assert sorted(n for n, _, _ in started) == ["aggregator", "source", "worker-0", "worker-1"]
    assert {h for _, _, h in started} == {how}
    assert not [p for _, p, _ in started if pid_alive(int(p))]  # every stage ended and was reaped
    # each stage logged under its own prefix, from its own pid, as a fresh interpreter does
    for name in ("aggregator", "source", "worker-0", "worker-1"):
        assert f"[{name}] " in log
    h5 = read_h5(tmp_path / "out" / "run.h5")
    assert h5["attrs"]["run_stop"]["reason"] == "completed"
    assert h5["frames"]["n_images"] == 6 and len(h5["frames"]["index"]) == 5


def _in_a_fresh_interpreter(code: str, *args: str) -> None:
    """Run ``code`` (its asserts) in a new interpreter: a test process may hold threads that forbid a fork."""
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=180,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr[-3000:]


NO_FORK_WITH_A_THREAD = """
import threading
from gelstream.stream.stage_fork import can_fork
assert can_fork()
release = threading.Event()
th = threading.Thread(target=release.wait, daemon=True)
th.start()
try:
    assert not can_fork()
finally:
    release.set()
    th.join()
"""


def test_no_fork_while_another_thread_runs():
    _in_a_fresh_interpreter(NO_FORK_WITH_A_THREAD)


FORKED_STAGE = """
import os, signal, sys
from pathlib import Path
from gelstream.stream.stage_fork import fork_stage
from gelstream.tests.stream_helpers import pid_alive, wait_for

log = Path(sys.argv[1])
done = fork_stage(["scenes"], log)
assert done.wait(timeout=60) == 0
assert "demo" in log.read_text()  # `gelstream scenes` printed the built-in scenes into the log
assert not pid_alive(done.pid)
bad = fork_stage(["worker", "--credit", "0", "--endpoints", "work=ipc:///nonexistent"], log)
assert bad.wait(timeout=60) == 2
assert "--credit" in log.read_text().splitlines()[-1]  # the stage's one-line error, as on a terminal
long = fork_stage(["worker", "--endpoints", "work=ipc:///nonexistent/w,collect=ipc:///nonexistent/c",
                   "--first-contact-s", "60"], log)
assert long.poll() is None
# its own session: a terminal's Ctrl-C reaches the supervisor only
wait_for(lambda: os.getsid(long.pid) == long.pid, timeout_s=10, what="the stage in its own session")
long.kill()
assert long.wait(timeout=10) == -signal.SIGKILL and not pid_alive(long.pid)
"""


def test_a_forked_stage_reports_its_status_its_output_and_a_kill(tmp_path):
    _in_a_fresh_interpreter(FORKED_STAGE, str(tmp_path / "run.log"))


def test_what_the_supervisor_imports_before_forking_leaves_it_forkable():
    """`preload` of every stage starts no thread that a fork would lose (rerun's runtime, numba's OpenMP pool)."""
    code = ("from gelstream.stream.stage_fork import can_fork, preload\n"
            "for stage in ('aggregator', 'source', 'worker'):\n"
            "    preload(stage)\n"
            "import sys, numba.np.ufunc.parallel as p\n"
            "assert 'rerun' not in sys.modules and not p._is_initialized\n"
            "assert can_fork()\n")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
