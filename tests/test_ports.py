"""Ports are bound at once (port 0, reported), and the rerun live server refuses a taken port."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

from gelstream.errors import ConfigError
from gelstream.stream.pipeline import Pipeline
from gelstream.stream.scene import load_scene
from gelstream.stream.sinks.rerun_sink import RerunSink
from gelstream.tests.sink_helpers import make_scene
from gelstream.tests.stream_helpers import write_scene


def _listening() -> tuple[socket.socket, int]:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s, s.getsockname()[1]


def test_a_tcp_run_binds_port_0_and_reports_the_ports_it_got(tmp_path):
    scene = load_scene(write_scene(tmp_path, n_frames=6, transport="tcp", rerun=False))
    out = tmp_path / "out"
    pipe = Pipeline(scene, out)
    summary = pipe.run(handle_signals=False)
    assert summary["run_stop"]["reason"] == "completed"
    log = (out / "run.log").read_text()
    # no port was chosen before the stages bound: their command lines say port 0
    assert "work=tcp://127.0.0.1:0,collect=tcp://127.0.0.1:0,events=tcp://127.0.0.1:0" in " ".join(
        pipe.procs["aggregator"].args)
    line = next(ln for ln in log.splitlines() if ln.startswith("[pipeline] endpoints: "))
    ports = {kv.split("=", 1)[0]: int(kv.rsplit(":", 1)[1]) for kv in line.split(": ", 1)[1].split(",")
             if not kv.startswith("bound=")}  # fmt: skip
    assert set(ports) == {"work", "collect", "events"} and all(p > 0 for p in ports.values())
    assert len(set(ports.values())) == 3
    assert f"listening: work=tcp://127.0.0.1:{ports['work']}" in log  # the source reports what it bound
    eps = json.loads((out / "endpoints.json").read_text())
    assert eps["events"] == f"tcp://127.0.0.1:{ports['events']}"


def test_the_rerun_server_refuses_a_taken_port_in_one_line_with_exit_2(tmp_path):
    held, port = _listening()
    try:
        path = write_scene(tmp_path, n_frames=4)
        path.write_text(path.read_text().replace("[outputs]\n", f"[outputs]\nrerun_serve = true\n"
                                                               f"rerun_serve_port = {port}\n"))  # fmt: skip
        out = tmp_path / "out"
        proc = subprocess.run([sys.executable, "-m", "gelstream", "run", str(path), "--out", str(out),
                               "--no-progress"], capture_output=True, text=True, timeout=120)  # fmt: skip
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and f"outputs.rerun_serve_port={port}" in lines[0]
        assert "already in use" in lines[0]
        assert not (out / "run.h5").exists() and not (out / "run.rrd").exists()
        # the sink itself refuses too (a port taken between the check and the aggregator's start)
        with pytest.raises(ConfigError, match="rerun_serve_port"):
            RerunSink(tmp_path / "x.rrd", make_scene(rerun_serve=True, rerun_serve_port=port), run_id="x",
                      overwrite=False)  # fmt: skip
    finally:
        held.close()
