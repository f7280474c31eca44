"""One configuration: a worker takes the run's PIV settings from its run_start, not from its own --scene."""

from __future__ import annotations

import json

import h5py
import pytest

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


def test_a_workers_thread_share_reaches_the_piv():
    import numpy as np

    from gelstream.contract.scene import scene_from_dict
    from gelstream.stream.codec import Pair
    from gelstream.stream.worker import PairAnalyser

    rng = np.random.default_rng(0)
    a = rng.integers(0, 4000, (128, 128)).astype(np.uint16)
    b = np.roll(a, 1, axis=1)
    scene = scene_from_dict({"name": "t", "description": "t", "interval_s": 1.0,
                             "source": {"kind": "tiff", "path": "x.tif"}}, origin="t")
    for threads, want in ((1, 1), (None, 2)):  # None: the preset's (workers = 2)
        pair = Pair(seq=1, index=1, time_s=0.0, wall_time=0.0, prev_index=0, prev_time_s=0.0, image=b,
                    prev_image=a)
        field, _ = PairAnalyser(scene, threads=threads).analyse(pair)
        assert field.settings["workers"] == want
        assert np.nanmedian(field.u) == pytest.approx(1.0, abs=0.05)
