"""`gelstream report`: per-run numbers against known series, conditions, tests on runs, tables, schema refusal."""

from __future__ import annotations

import csv
import json

import h5py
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


def _write_run(out_dir, *, seed: int, n: int = 120, name: str = "run", c_sd: float = 0.1, t0_s: float = T0_S,
               detach: bool = True, summary: dict | None = None) -> None:
    """A run whose accumulated strain is 0 until t0 then -AMP (1 - exp(-(t-t0)/TAU)), plus small noise.

    ``cos2theta`` is N(0, c_sd) per frame, ``q_abs`` uniform, activity exp(-0.05 t) after a detachment at 25 s.
    """
    rng = np.random.default_rng(seed)
    scene = scene_from_dict({
        "name": name, "interval_s": DT_S, "source": {"kind": "synthetic"},
        "outputs": {"rerun": False, "keep_frames": False},
    })
    sinks = open_sinks(out_dir, scene, run_id=f"r{seed}-{name}", versions={"gelstream": "test"}, overwrite=False,
                       has_truth=False)
    t = np.arange(n) * DT_S - 5.0
    cum = np.where(t > t0_s, -AMP * (1 - np.exp(-(t - t0_s) / TAU_S)), 0.0) + rng.normal(0, 2e-4, n)
    x = y = np.arange(4, dtype=np.float32) * 16 + 8
    for i in range(n):
        z = np.zeros((4, 4), np.float32)
        field = VectorField(x=x, y=y, u=z, v=z, valid=np.ones((4, 4), bool), quality=z + 1)
        metrics = {
            "hencky_areal_cum": float(cum[i]),
            "q_abs": float(rng.uniform(0.1, 0.3) + (0.4 if t[i] > t0_s else 0)),
            "cos2theta": float(rng.normal(0.0, c_sd)),
            "nematic_order": float(rng.uniform(0.2, 0.4)),
            "activity": float(np.exp(-0.05 * t[i])),
        }
        maps = {"hencky_areal_cum_field": (cum[i] * (1 + 0.1 * rng.normal(0, 1, (4, 4)))).astype(np.float32)}
        for s in sinks:
            s.write_result(PairResult(index=i + 1, time_s=float(t[i]), field=field, metrics=metrics, maps=maps))
    for s in sinks:
        if detach:
            s.write_event(Event("detachment", 30, 25.0, 0.9, "test"))
        s.close({"reason": "completed", **({"analysis_summary": summary} if summary else {})})


def test_report_recovers_known_stall_rise_tau_and_decay(tmp_path):
    _write_run(tmp_path / "a", seed=1)
    summary = make_report([tmp_path / "a" / "run.h5"], tmp_path / "rep", n_boot=200)
    run = next(iter(summary["runs"].values()))
    # the series leaves a 2e-4 baseline (t < 0) within a few frames of T0; 10%->90% of an exponential is TAU ln 9
    assert T0_S <= run["stall_field_s"] <= T0_S + 4 * DT_S
    assert run["rise_s"] == pytest.approx(TAU_S * np.log(9), rel=0.1)
    assert run["tau_s"] == pytest.approx(TAU_S, rel=0.05)  # fitted from the detachment on: memoryless, same tau
    assert run["final_field"] == pytest.approx(-AMP * (1 - np.exp(-(114 - T0_S) / TAU_S)), abs=1e-3)
    # activity exp(-0.05 t): the decay rate fitted after the detachment is 0.05 /s
    assert run["decay_after_per_s"] == pytest.approx(0.05, rel=0.05)
    for name in ("strain", "activity", "order", "kurtosis", "correlation", "timing", "kymograph"):
        data = (tmp_path / "rep" / f"{name}.png").read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name
    html = (tmp_path / "rep" / "index.html").read_text()
    for png in summary["figures"]["strain"]:
        assert png in html and (tmp_path / "rep" / png).is_file()  # relative links: opens without a server
    with (tmp_path / "rep" / "summary.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1 and float(rows[0]["stall_field_s"]) == pytest.approx(run["stall_field_s"])
    assert "frames pooled" in (tmp_path / "rep" / "summary.md").read_text()
    assert json.loads((tmp_path / "rep" / "summary.json").read_text())["runs"]


def test_conditions_are_compared_on_runs_and_pooled_frames_get_a_block_bootstrap(tmp_path):
    # 3 "free" runs with C(t) sd 0.05 and stall at 20 s, 3 "pinned" runs with sd 0.3 and stall at 40 s
    for s in range(3):
        # the onsets differ by a frame or two between runs (the step test finds each at its first frame)
        _write_run(tmp_path / f"free{s}", seed=s, name="free", c_sd=0.05, detach=False, t0_s=T0_S + 1.5 * s)
        _write_run(tmp_path / f"pin{s}", seed=10 + s, name="pinned", c_sd=0.3, t0_s=40.0 + 1.5 * s)
    # a folder of run folders
    summary = make_report([tmp_path], tmp_path / "rep", group_by="name", n_boot=300, figures=False)
    assert {c: len(p) for c, p in summary["conditions"].items()} == {"free": 3, "pinned": 3}
    stall = next(t for t in summary["per_run_tests"] if t["value"] == "stall_field_s")
    assert (stall["n_a"], stall["n_b"]) == (3, 3) and stall["units"] == "runs"
    assert stall["mean_a"] == pytest.approx(20, abs=4) and stall["mean_b"] == pytest.approx(40, abs=4)
    assert stall["welch_p"] < 0.01 and 0 < stall["mann_whitney_p"] <= 0.1  # 3 vs 3: MW cannot go below 0.1
    var = [t for t in summary["phase_tests"] if t["metric"] == "cos2theta"]
    assert var and all(t["levene_center"] == "median" for t in var)
    contr = next(t for t in var if t["phase"] == "contraction")
    assert contr["var_b"] / contr["var_a"] == pytest.approx(36, rel=0.5)
    assert contr["levene_p"] < 1e-6 and contr["bootstrap_p_runs"] < 0.05 and contr["runs_a"] == 3
    mean = make_report([tmp_path], tmp_path / "rep_mean", group_by="name", levene_center="mean", n_boot=200,
                       figures=False)
    assert all(t["levene_center"] == "mean" for t in mean["phase_tests"])
    # a CSV names the conditions by folder name
    table = tmp_path / "conds.csv"
    table.write_text("run,condition\n" + "".join(f"free{s},A\npin{s},B\n" for s in range(3)))
    by_csv = make_report([tmp_path / f"free{s}" for s in range(3)] + [tmp_path / "pin0"], tmp_path / "rep_csv",
                         group_by=str(table), n_boot=200, figures=False)
    assert {c: len(p) for c, p in by_csv["conditions"].items()} == {"A": 3, "B": 1}
    table.write_text("run,condition\nfree0,A\n")
    with pytest.raises(InputError, match="free1"):
        make_report([tmp_path / "free0", tmp_path / "free1"], tmp_path / "rep_bad", group_by=str(table))


def test_report_refuses_another_schema_version_saying_what_to_do(tmp_path):
    _write_run(tmp_path / "a", seed=1)
    with h5py.File(tmp_path / "a" / "run.h5", "r+") as f:
        f.attrs["schema_version"] = 1
    with pytest.raises(InputError, match=r"schema_version 1.*re-analyse"):
        make_report([tmp_path / "a" / "run.h5"], tmp_path / "rep")


def test_report_cli_refuses_to_overwrite_and_names_bad_input(tmp_path, capsys):
    _write_run(tmp_path / "a", seed=1)
    run_h5 = str(tmp_path / "a" / "run.h5")
    assert main(["report", run_h5, "--out", str(tmp_path / "rep"), "--no-figures"]) == 0
    assert "stall" in capsys.readouterr().out
    assert main(["report", run_h5, "--out", str(tmp_path / "rep"), "--no-figures"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    with pytest.raises(OutputExistsError):
        make_report([run_h5], tmp_path / "rep")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    with pytest.raises(InputError, match=r"junk\.h5"):
        make_report([tmp_path / "junk.h5"], tmp_path / "rep2")
    with pytest.raises(InputError, match="group-by"):
        make_report([run_h5], tmp_path / "rep3", group_by="colour")


def test_exponential_rise_and_front_fits_against_known_curves():
    from gelstream.analysis.fits import exponential_rise, front_speed, strain_kymograph

    t = np.arange(0, 100.0, 2.0)
    x = -0.1 * (1 - np.exp(-(t - 10) / 12.0))
    x[t < 10] = 0
    f = exponential_rise(t, x, t0_s=10.0)
    assert f.tau_s == pytest.approx(12.0, rel=1e-4) and f.amplitude == pytest.approx(-0.1, rel=1e-4)
    assert np.isnan(exponential_rise(t[:3], x[:3]).tau_s)
    # a contracted band that widens at 2 px/s from the middle of 40 columns of 1 px: two fronts at 1 px/s each
    cols = np.arange(40.0)
    T = np.arange(0, 15.0)
    fields = np.zeros((len(T), 3, len(cols)))
    for i, ti in enumerate(T):
        fields[i][:, np.abs(cols - 19.5) < ti] = -0.1
    ky = strain_kymograph(fields)
    fr = front_speed(ky, T, cols)
    assert fr.exists and fr.speed_px_per_s == pytest.approx(1.0, rel=0.05)
    uniform = np.repeat(np.linspace(0, -0.1, len(T))[:, None, None], 3, axis=1) * np.ones((1, 3, len(cols)))
    none = front_speed(strain_kymograph(uniform), T, cols)
    assert not none.exists and "everywhere at once" in none.reason


def test_count_bursts_finds_jumps_above_the_earlier_rows_only():
    from gelstream.tools.report_data import count_bursts

    smooth = 3.0 + 0.05 * np.sin(np.arange(40))
    assert count_bursts(smooth) == 0
    burst = smooth.copy()
    burst[[15, 16, 30]] = [9.0, 8.0, 12.0]  # two bursts (15-16 is one), the decay of a free gel is none
    assert count_bursts(burst) == 2
    assert count_bursts(np.linspace(10, 2, 40)) == 0


def test_the_report_takes_the_stall_the_live_analysis_found(tmp_path):
    # live, the field stall is tested on the median step over the gel interior (not in run.h5): the report
    # must give the live value where the run's run_stop has it, and its own only for a run without one
    from gelstream.tools.report_data import load_run, per_run

    live = {"stall_time_s": 29.0, "stall_reason_code": 0.0, "stall_time_boundary_s": 31.0,
            "stall_boundary_reason_code": 0.0}
    _write_run(tmp_path / "live", seed=1, summary=live)
    v = per_run(load_run(tmp_path / "live" / "run.h5"))
    assert v["stall_field_s"] == 29.0 and v["stall_boundary_s"] == 31.0 and v["stall_reason"] == ""
    _write_run(tmp_path / "nan", seed=1, summary={**live, "stall_time_s": float("nan"), "stall_reason_code": 1.0})
    v = per_run(load_run(tmp_path / "nan" / "run.h5"))
    assert np.isnan(v["stall_field_s"]) and v["stall_reason"] == "no pre-uncaging frames"
    _write_run(tmp_path / "none", seed=1)
    v = per_run(load_run(tmp_path / "none" / "run.h5"))
    assert T0_S <= v["stall_field_s"] <= T0_S + 4 * DT_S  # recomputed from the stored steps
