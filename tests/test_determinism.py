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


def test_a_worker_killed_mid_block_changes_no_result(tmp_path):
    """SIGKILL the worker holding a block mid-way: its pairs are re-sent to the other with the block's earlier
    frames, which recomputes the chain, so every /piv and /metrics entry equals an uninterrupted run's.
    Before, a re-sent pair started a new chain without predictor (/piv/predictor_used False there)."""
    from gelstream.tests.stream_helpers import Stages, pairs_in, wait_for

    block = 100  # long enough that w1 is still inside one when it is killed (seconds on a loaded machine)
    # as fast as consumed, so w1 always holds its credit's worth of unconfirmed pairs when it is killed
    # (at real pacing a quiet machine analyses each pair before the next frame comes: nothing to re-send)
    path = write_scene(tmp_path, n_frames=140, pacing="max", motion="free", rerun=False,
                       peer_timeout_s=3.0, name="killed.toml")
    # the source waits for both workers before it deals: the first to join gets block 1, the other block 2
    path.write_text(path.read_text().replace(
        "[stream]\n", f"[stream]\nblock_pairs = {block}\nn_workers = 2\njoin_wait_s = 120\n"))
    ref_out = tmp_path / "ref"
    summary = Pipeline(load_scene(path), ref_out, n_workers=1, pacing="max").run(handle_signals=False)
    assert summary["run_stop"]["reason"] == "completed"
    st = Stages(tmp_path, path, ["w1", "w2"])
    out, log = st.out, st.log
    try:
        wait_for(lambda: pairs_in(out) >= 2, timeout_s=90, what="block 1 at work")
        first = re.search(r"first worker (w\d) ready", log.read_text()).group(1)
        st.kill(first)  # mid-block: it holds unconfirmed pairs of block 1
        st.wait_end()
    finally:
        st.stop_all()
    one, two = read_h5(ref_out / "run.h5"), read_h5(out / "run.h5")
    doc = two["attrs"]["run_stop"]
    c = doc["counts"]
    assert doc["reason"] == "completed" and doc["gaps"] == [] and c["workers_lost"] == 1
    assert c["resent_pairs"] >= 1 and c["resent_chains"] >= 1 and c.get("pairs_cold_restart", 0) == 0, c
    np.testing.assert_array_equal(two["frames"]["index"], np.arange(1, 140))
    np.testing.assert_array_equal(one["frames"]["index"], two["frames"]["index"])
    for key in ("u", "v", "valid", "quality", "predictor_used", "predictor_rejected"):
        np.testing.assert_array_equal(two["piv"][key], one["piv"][key], err_msg=f"/piv/{key}")
    for name, values in one["metrics"].items():
        np.testing.assert_array_equal(two["metrics"][name], values, err_msg=f"/metrics/{name}")
    np.testing.assert_array_equal(two["piv"]["predictor_used"], (two["frames"]["index"] - 1) % block != 0)
