"""Deterministic results (issue 14 item 8): one worker and two give the same fields, field by field.

Pairs are dealt in blocks of ``stream.block_pairs``; the first pair of a block runs without predictor,
the others with the field of the pair before, computed on the same worker. So which worker did a pair
changes nothing. Before (a worker used its own last field whenever it had done seq - 1), the 2-worker
run used the predictor only where a worker happened to get two consecutive pairs: fields differed.
"""

from __future__ import annotations

import re

import numpy as np

from gelstream.stream.pipeline import Pipeline
from gelstream.stream.scene import load_scene
from gelstream.stream.sinks.readback import read_h5
from gelstream.tests.stream_helpers import write_scene

BLOCK = 4


def _run(tmp_path, n_workers: int) -> tuple[dict, str]:
    path = write_scene(tmp_path, n_frames=25, motion="free", rerun=False, name=f"scene{n_workers}.toml")
    path.write_text(path.read_text().replace("[stream]\n", f"[stream]\nblock_pairs = {BLOCK}\n"))
    out = tmp_path / f"w{n_workers}"
    summary = Pipeline(load_scene(path), out, n_workers=n_workers).run(handle_signals=False)
    assert summary["run_stop"]["reason"] == "completed" and summary["run_stop"]["gaps"] == []
    return read_h5(out / "run.h5"), (out / "run.log").read_text()


def test_one_and_two_workers_give_the_same_results_field_by_field(tmp_path):
    one, _ = _run(tmp_path, 1)
    two, log = _run(tmp_path, 2)
    done = [int(n) for n in re.findall(r"\[worker-\d\].*stopped.*'pairs_done': (\d+)", log)]
    assert len(done) == 2 and sum(done) == 24, done  # both workers analysed pairs
    np.testing.assert_array_equal(one["frames"]["index"], np.arange(1, 25))
    np.testing.assert_array_equal(two["frames"]["index"], one["frames"]["index"])
    for key in ("u", "v", "valid", "quality"):
        np.testing.assert_array_equal(two["piv"][key], one["piv"][key], err_msg=f"/piv/{key}")
    for name, values in one["metrics"].items():
        np.testing.assert_array_equal(two["metrics"][name], values, err_msg=f"/metrics/{name}")
    # the predictor was used exactly off the block starts, in both runs
    starts = (one["frames"]["index"] - 1) % BLOCK == 0
    for h5 in (one, two):
        np.testing.assert_array_equal(h5["piv"]["predictor_used"], ~starts)
