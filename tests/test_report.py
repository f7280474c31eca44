"""`gelstream report`: figures and summary from run.h5 files with known series."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gelstream.analysis.events import Event
from gelstream.analysis.vectorfield import VectorField
from gelstream.cli import main
from gelstream.errors import InputError, OutputExistsError
from gelstream.stream.results import PairResult
from gelstream.stream.scene import scene_from_dict
from gelstream.stream.sinks import open_sinks
from gelstream.tools.report import make_report

T0_S, TAU_S, AMP, DT_S = 20.0, 15.0, 0.08, 1.0


def _write_run(out_dir, *, seed: int, n: int = 120, name: str = "run") -> None:
    """A run whose accumulated strain is 0 until T0 then -AMP (1 - exp(-(t-T0)/TAU)), plus small noise."""
    rng = np.random.default_rng(seed)
    scene = scene_from_dict({
        "name": name, "interval_s": DT_S, "source": {"kind": "synthetic"},
        "outputs": {"rerun": False, "keep_frames": False},
    })
    sinks = open_sinks(out_dir, scene, run_id=f"r{seed}", versions={"gelstream": "test"}, overwrite=False,
                       has_truth=False)
    t = np.arange(n) * DT_S - 5.0
    cum = np.where(t > T0_S, -AMP * (1 - np.exp(-(t - T0_S) / TAU_S)), 0.0) + rng.normal(0, 2e-4, n)
    x = y = np.arange(4, dtype=np.float32) * 16 + 8
    for i in range(n):
        z = np.zeros((4, 4), np.float32)
        field = VectorField(x=x, y=y, u=z, v=z, valid=np.ones((4, 4), bool), quality=z + 1)
        metrics = {
            "hencky_areal_cum": float(cum[i]),
            "q_abs": float(rng.uniform(0.1, 0.3) + (0.4 if t[i] > T0_S else 0)),
            "cos2theta": float(rng.uniform(0.0, 0.2)),
            "activity": float(np.exp(-0.05 * t[i])),
        }
        maps = {"hencky_areal": rng.normal(0, 1, (4, 4)).astype(np.float32)}
        for s in sinks:
            s.write_result(PairResult(index=i + 1, time_s=float(t[i]), field=field, metrics=metrics, maps=maps))
    for s in sinks:
        s.write_event(Event("detachment", 30, 25.0, 0.9, "test"))
        s.close({"reason": "completed"})


def test_report_recovers_known_stall_and_rise_times(tmp_path):
    _write_run(tmp_path / "a", seed=1)
    summary = make_report([tmp_path / "a" / "run.h5"], tmp_path / "rep")
    run = next(iter(summary["runs"].values()))
    # the series leaves a 2e-4 baseline within a few frames of T0; 10%->90% of an exponential is TAU ln 9
    assert T0_S <= run["stall_time_s"] <= T0_S + 4 * DT_S
    assert run["rise_time_s"] == pytest.approx(TAU_S * np.log(9), rel=0.1)
    # activity exp(-0.05 t): the decay rate fitted after the detachment is 0.05 /s
    assert run["activity_decay"]["after"]["rate_per_s"] == pytest.approx(0.05, rel=0.05)
    for name in ("strain.png", "activity.png", "order.png", "intermittency.png"):
        data = (tmp_path / "rep" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    assert json.loads((tmp_path / "rep" / "summary.json").read_text())["runs"]


def test_report_compares_runs_per_phase(tmp_path):
    _write_run(tmp_path / "a", seed=1, name="pinned")
    _write_run(tmp_path / "b", seed=2, name="free")
    summary = make_report([tmp_path / "a" / "run.h5", tmp_path / "b" / "run.h5"], tmp_path / "rep")
    (key, per_phase), *_ = summary["tests"].items()
    assert key.startswith("q_abs")
    assert per_phase, "no phase present in both runs"
    for res in per_phase.values():
        assert res["levene_center"] == "mean"
        assert 0.0 <= res["welch_p"] <= 1.0


def test_report_cli_refuses_to_overwrite_and_names_bad_input(tmp_path, capsys):
    _write_run(tmp_path / "a", seed=1)
    run_h5 = str(tmp_path / "a" / "run.h5")
    assert main(["report", run_h5, "--out", str(tmp_path / "rep")]) == 0
    assert "stall" in capsys.readouterr().out
    assert main(["report", run_h5, "--out", str(tmp_path / "rep")]) == 2
    assert "--overwrite" in capsys.readouterr().err
    with pytest.raises(OutputExistsError):
        make_report([run_h5], tmp_path / "rep")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(InputError, match=r"junk\.h5"):
        make_report([tmp_path / "junk.h5"], tmp_path / "rep2")
