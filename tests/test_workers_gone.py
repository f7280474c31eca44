"""Workers that stall or vanish (issue 14 item 7), over real processes: no frame is lost, the run says why.

- A stalled but living worker (no result for ``stream.result_timeout_s``) has its pairs re-sent to the
  others and rejoins when it answers again.
- With no worker left the source reads on for ``peer_timeout_s`` (frames past the flow window are
  recorded alone); a worker that comes back in that time takes the pending pairs on.
- Past that the pending pairs are given up and the source reads the recording to its end, every frame
  recorded alone; a worker started later joins and analyses the pairs from then on.
- A run in which any pair went unanalysed ends ``worker_lost`` (exit 3 for ``gelstream run``), never
  ``completed``.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

from gelstream.stream.sinks.readback import read_h5
from gelstream.tests.stream_helpers import Stages, pairs_in, pause, wait_for, write_scene


def _scene(tmp_path: Path, **stream: float) -> Path:
    path = write_scene(tmp_path, n_frames=stream.pop("n_frames", 60), pacing="realtime",
                       interval_s=stream.pop("interval_s", 0.1), rerun=False,
                       peer_timeout_s=stream.pop("peer_timeout_s", 30.0))
    extra = "".join(f"{k} = {v}\n" for k, v in stream.items())
    path.write_text(path.read_text().replace("[stream]\n", f"[stream]\n{extra}"))
    return path


def _check_every_frame_recorded(doc: dict, h5: dict) -> dict:
    c = doc["counts"]
    assert doc["gaps"] == []
    assert c["frames_sent"] == c["frames_recorded"] == h5["frames"]["n_images"]
    assert c["results"] + c.get("frames_alone", 0) + 1 == c["frames_sent"]
    assert len(h5["frames"]["index"]) == c["results"]
    return c


def test_a_stalled_worker_has_its_pairs_resent_and_rejoins(tmp_path):
    """SIGSTOP one of two workers for 3 s (its peer timeout is 30 s: alive): its pairs go to the other after 1.5 s."""
    scene = _scene(tmp_path, n_frames=120, result_timeout_s=1.5, block_pairs=4)
    st = Stages(tmp_path, scene, ["w1", "w2"])
    out, log = st.out, st.log
    try:
        wait_for(lambda: pairs_in(out) >= 8, timeout_s=60, what="8 pairs analysed")
        pause(st.workers["w1"], 3.0)
        st.wait_end()
    finally:
        st.stop_all()
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    assert doc["reason"] == "completed"
    c = _check_every_frame_recorded(doc, h5)
    assert c["frames_sent"] == 120 and c["results"] == 119  # every pair analysed, the stalled one's by the other
    assert c["workers_stalled"] >= 1 and c["resent_pairs"] >= 1 and c["workers_rejoined"] >= 1
    assert c.get("workers_lost", 0) == 0
    text = log.read_text()
    assert "stalled" in text and "Traceback" not in text


def test_the_source_reads_on_without_workers_and_a_returning_worker_finishes_the_run(tmp_path):
    """The only worker stalls (SIGSTOP 3 s): frames keep being read and recorded; it comes back within
    peer_timeout_s = 6 s and takes the run on with every frame recorded, those past the window alone: as
    those pairs were never analysed, the run ends worker_lost (issue 14 item 2), not completed."""
    scene = _scene(tmp_path, n_frames=100, interval_s=0.05, peer_timeout_s=6.0, result_timeout_s=0.8)
    st = Stages(tmp_path, scene, ["w1"])
    out, log = st.out, st.log
    try:
        wait_for(lambda: pairs_in(out) >= 5, timeout_s=60, what="5 pairs analysed")
        pause(st.workers["w1"], 3.0)
        st.wait_end()
    finally:
        st.stop_all()
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    # before: 'completed' although frames_unanalysed >= 1 (below); a run with unanalysed pairs is worker_lost
    assert doc["reason"] == "worker_lost"
    c = _check_every_frame_recorded(doc, h5)
    assert c["frames_sent"] == 100
    # frames past the window went alone; pairs still pending whose frames the aggregator could hold no longer
    # (more than MAX_PENDING recorded frames waiting) were given up there: counted, not lost
    assert c["frames_unanalysed"] >= 1
    assert c["frames_alone"] == c["frames_unanalysed"] + c.get("fields_missing", 0)
    assert c["workers_stalled"] >= 1 and c["workers_rejoined"] >= 1
    text = log.read_text()
    assert "no worker left: reading on" in text and "answers again" in text


def test_with_no_worker_back_the_run_ends_worker_lost_with_every_frame_read_recorded(tmp_path):
    """The only worker stalls for good: after peer_timeout_s without workers the pending pairs are given up
    and the source reads the recording to its end; every frame is recorded, the run ends worker_lost."""
    scene = _scene(tmp_path, n_frames=400, interval_s=0.025, peer_timeout_s=2.0, result_timeout_s=0.8)
    st = Stages(tmp_path, scene, ["w1"])
    out, log = st.out, st.log
    try:
        wait_for(lambda: pairs_in(out) >= 5, timeout_s=60, what="5 pairs analysed")
        os.kill(st.workers["w1"].pid, signal.SIGSTOP)  # for good (continued by stop_all)
        st.src.wait(timeout=60)  # 10 s of frames
        st.agg.wait(timeout=30)
    finally:
        st.stop_all()
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    assert doc["reason"] == "worker_lost"
    c = _check_every_frame_recorded(doc, h5)
    # before: the source stopped reading peer_timeout_s after the loss (took < 15 s, 5 < frames_sent < 400)
    assert c["frames_sent"] == 400 and 5 <= c["results"] < 399 and c["frames_unanalysed"] >= 1
    assert c["pairs_given_up"] >= 1 and "given up; reading on to the end" in log.read_text()
    _check_unanalysed_listed(doc, h5, n_frames=400)


def _check_unanalysed_listed(doc: dict, h5: dict, *, n_frames: int) -> None:
    """The analysed pairs and the run-stop's `unanalysed` ranges are exactly the seqs 1..n_frames-1."""
    unanalysed = {s for a, b in doc["unanalysed"] for s in range(a, b + 1)}
    analysed = {int(i) for i in h5["frames"]["index"]}  # synthetic frames: index = seq
    assert not analysed & unanalysed
    assert analysed | unanalysed == set(range(1, n_frames))
    assert doc["counts"]["frames_unanalysed"] == len(unanalysed) == doc["counts"]["frames_alone"]


def test_a_worker_started_after_the_give_up_joins_and_the_run_goes_on_analysing(tmp_path):
    """SIGKILL the only worker; past peer_timeout_s its pairs are given up and frames recorded alone; a new
    `gelstream worker --endpoints` then joins and analyses the pairs from then on (issue 11 item 1): every
    frame recorded, every pair either analysed or listed unanalysed, the run ends worker_lost."""
    scene = _scene(tmp_path, n_frames=400, interval_s=0.05, peer_timeout_s=3.0)  # 20 s: w2 starts in time
    st = Stages(tmp_path, scene, ["w1"])
    out, log = st.out, st.log
    try:
        wait_for(lambda: pairs_in(out) >= 5, timeout_s=60, what="5 pairs analysed")
        st.kill("w1")
        wait_for(lambda: "given up; reading on" in log.read_text(), timeout_s=30, what="the pairs given up")
        given_up_at = pairs_in(out)
        st.add_worker("w2")
        st.wait_end()
    finally:
        st.stop_all()
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    assert doc["reason"] == "worker_lost"
    c = _check_every_frame_recorded(doc, h5)
    assert c["frames_sent"] == 400 and c["workers_lost"] == 1
    assert c["results"] > given_up_at + 20, "the worker started later analysed pairs"
    assert max(int(i) for i in h5["frames"]["index"]) == 399  # up to the last frame
    _check_unanalysed_listed(doc, h5, n_frames=400)
    assert "a worker is back" in log.read_text()
