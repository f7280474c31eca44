"""One configuration: a worker takes the run's PIV settings from its run_start, not from its own --scene."""

from __future__ import annotations

import json

import h5py

from gelstream.stream.sockets import default_endpoints
from gelstream.tests.stream_helpers import gelstream, stop, write_scene


def test_a_worker_started_with_another_scene_uses_the_runs_piv_settings(tmp_path):
    run_scene = write_scene(tmp_path, n_frames=6, rerun=False, name="run.toml")
    run_scene.write_text(run_scene.read_text().replace("[metrics]", '[piv]\npreset = "fast"\n\n[metrics]'))
    own = write_scene(tmp_path, n_frames=6, rerun=False, name="own.toml")
    own.write_text(own.read_text().replace("[metrics]", '[piv]\npreset = "accurate"\nwindow_px = 16\n\n[metrics]'))
    eps = default_endpoints(transport="ipc", run_dir=tmp_path / "s").as_arg()
    out, log = tmp_path / "out", tmp_path / "stages.log"
    agg = gelstream("aggregator", "--scene", str(run_scene), "--endpoints", eps, "--out", str(out), log=log)
    src = gelstream("source", "--scene", str(run_scene), "--endpoints", eps, log=log)
    wrk = gelstream("worker", "--scene", str(own), "--endpoints", eps, log=log)
    try:
        agg.wait(timeout=90)
        src.wait(timeout=10)
        wrk.wait(timeout=10)
    finally:
        stop(agg, src, wrk)
    assert agg.returncode == 0, log.read_text()[-2000:]
    with h5py.File(out / "run.h5", "r") as f:
        used = json.loads(f.attrs["piv_settings_used"])
        recorded = json.loads(f.attrs["piv_settings"])
        assert f["frames/index"].shape[0] == 5
        assert f["piv/predictor_used"].shape == (5,)
    assert used["preset"] == "fast" and used["window_px"] == 32  # the run's, not the worker's accurate/16
    assert recorded["preset"] == "fast"
    assert "PIV {'preset': 'fast'}" in log.read_text()
