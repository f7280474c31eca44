"""run.h5's pair rows written in blocks (`Hdf5Sink` ``block_rows``): the same file as pair by pair, whole rows."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from gelstream.analysis.events import Event
from gelstream.analysis.vectorfield import VectorField
from gelstream.errors import ConfigError
from gelstream.stream.sinks import open_sinks
from gelstream.stream.sinks.readback import read_h5
from gelstream.tests.sink_helpers import GRID_X, GRID_Y, make_frame, make_result, make_scene

N = 11


def _feed(sink, *, truth: bool) -> None:
    sink.write_frame(make_frame(0))
    for i in range(1, N + 1):
        sink.write_frame(make_frame(i), flush=False)
        metrics = {"hencky_areal": -0.001 * i, "q_abs": 0.1 * i}
        if i >= 5:
            metrics["late_metric"] = 2.0 * i  # first appears after the first pair: written at close
        if i == 7:
            del metrics["q_abs"]  # a pair without one metric: NaN in its row
        r = make_result(i, metrics=metrics, truth={"mean_areal_hencky": -0.01 * i, "detached": i > 8,
                                                   "n_pinned": 20 - i} if truth else None)
        if i == 6:  # another PIV grid: stored as NaN
            f = r.field
            object.__setattr__(r, "field", VectorField(x=f.x[:-1], y=f.y, u=f.u[:, :-1], v=f.v[:, :-1],
                                                       valid=f.valid[:, :-1], quality=f.quality[:, :-1]))
        if i == 9:
            object.__setattr__(r, "maps", {"mask": r.maps["mask"]})  # one map missing in this row
        sink.write_result(r)
        if i == 4:
            sink.write_event(Event("stall_end", 4, 4.0, 0.5, "test"))
        if i == 8:
            sink.set_time_origin(1.0)  # shifts every time so far, waiting rows included
        sink.flush()


def _run(path, block_rows, truth=True):
    (sink,) = open_sinks(path, make_scene(rerun=False), run_id="r", versions={}, overwrite=False,
                         has_truth=truth, block_rows=block_rows)
    _feed(sink, truth=truth)
    sink.close({"reason": "completed"})
    return read_h5(path / "run.h5")


def _equal(a, b, where=""):
    assert type(a) is type(b) or (np.ndim(a) and np.ndim(b)), where
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _equal(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _equal(x, y, f"{where}[{i}]")
    else:
        np.testing.assert_array_equal(a, b, err_msg=where)


def test_blocks_write_the_same_file_as_pair_by_pair(tmp_path):
    one = _run(tmp_path / "one", 1)
    blocks = _run(tmp_path / "blocks", 4)
    for h in (one, blocks):
        h["attrs"].pop("sink_counts")
    _equal(one, blocks)
    # and the file holds what was written, not only the same as before
    np.testing.assert_array_equal(blocks["frames"]["index"], np.arange(1, N + 1))
    # the origin moved 1 s later after pair 8: every time written by then (waiting rows too) shifts, later ones
    # come shifted by the caller
    i = np.arange(1, N + 1)
    np.testing.assert_allclose(blocks["frames"]["time_s"], np.where(i <= 8, 2.0 * i - 5.0, 2.0 * i - 4.0))
    assert np.isnan(blocks["metrics"]["q_abs"][6]) and blocks["metrics"]["q_abs"][7] == pytest.approx(0.8)
    assert np.isnan(blocks["piv"]["u"][5]).all() and not np.isnan(blocks["piv"]["u"][6]).any()
    np.testing.assert_array_equal(blocks["metrics"]["late_metric"][:4], np.nan)
    np.testing.assert_allclose(blocks["metrics"]["late_metric"][4:], 2.0 * np.arange(5, N + 1))
    assert np.isnan(blocks["maps"]["strain_xx"][8]).all()
    np.testing.assert_array_equal(blocks["truth"]["n_pinned"], 20 - np.arange(1, N + 1))
    np.testing.assert_array_equal(blocks["truth"]["detached"], np.arange(1, N + 1) > 8)
    assert [e["kind"] for e in blocks["events"]] == ["stall_end"]


def test_rows_come_whole_in_blocks_and_index_last(tmp_path):
    (sink,) = open_sinks(tmp_path, make_scene(rerun=False), run_id="r", versions={}, overwrite=False,
                         has_truth=False, block_rows=3)
    sink.block_s = 3600.0  # only the row count decides here
    seen = []
    with h5py.File(tmp_path / "run.h5", "r", libver="latest", swmr=True) as f:
        for i in range(1, 8):
            sink.write_frame(make_frame(i))
            sink.write_result(make_result(i))
            sink.flush()
            for name in ("frames/index", "metrics/q_abs", "frames/time_s"):
                f[name].refresh()
            seen.append((f["frames/index"].shape[0], f["metrics/q_abs"].shape[0]))
        sink.block_s = 0.0  # due at once: the next flush writes what waits
        sink.flush()
        f["frames/index"].refresh()
        f["metrics/q_abs"].refresh()
        seen.append((f["frames/index"].shape[0], None))
        np.testing.assert_allclose(f["metrics/q_abs"][()], 0.1 * np.arange(1, 8))
    sink.close({"reason": "completed"})
    assert [s[0] for s in seen] == [0, 0, 3, 3, 3, 6, 6, 7]
    assert all(q >= k for k, q in seen[:-1])  # a reader never sees an index row before its data


def test_bad_block_settings_name_the_parameter(tmp_path):
    with pytest.raises(ConfigError, match="block_rows"):
        open_sinks(tmp_path, make_scene(rerun=False), run_id="r", versions={}, overwrite=False, has_truth=False,
                   block_rows=0)
    assert GRID_X.size and GRID_Y.size
