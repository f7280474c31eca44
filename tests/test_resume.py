"""Resume after a stage dies (issue 11 item 1), over real processes, real sockets and real HDF5 files.

The reference of every comparison is the same scene run without interruption: a resumed run must
hold the same /metrics, /piv, /maps, /frames, /offline and /events, bitwise (one machine, one build).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from gelstream.stream.pipeline import Pipeline
from gelstream.stream.resume import inspect_run, prepare_resume
from gelstream.stream.scene import load_scene
from gelstream.stream.sinks.readback import read_h5, read_rrd
from gelstream.stream.sockets import default_endpoints
from gelstream.tests.stream_helpers import Stages, gelstream, pairs_in, stop, wait_for, write_scene
from gelstream.tools.compare_runs import compare

# two channels: t = 0 is found from the data (frame 4), so the replay needs the source's own times back;
# the PIV predictor on, in blocks of 4 pairs: a resume restarts at a block's first pair (no predictor, as uninterrupted)
SCENE = """\
schema_version = 1
name = "resume-test"
pixel_size_um = 0.65
interval_s = 20.0

[source]
kind = "synthetic"
motion = "pinned-detach"
n_frames = {n_frames}
height_px = 96
width_px = 128
seed = 4
uncaging_frame = 4
detach_frame = 22
strain_rate_per_frame = 0.01
gel_width_px = 112
gel_height_px = 60
channels = 2
flash_frames = [4]
bleach_per_min = 3.0
noise_rel = 0.03

[boundary]
kind = "pinned"
left_wall_px = 6
right_wall_px = 122

[piv]
preset = "fast"
use_predictor = true

[outputs]
rerun = {rerun}
rerun_image_downsample = 4

[stream]
heartbeat_s = 0.2
peer_timeout_s = 2.0
block_pairs = 4
"""


def _scene(folder: Path, *, n_frames: int = 40, rerun: bool = False, name: str = "scene.toml") -> Path:
    path = folder / name
    path.write_text(SCENE.format(n_frames=n_frames, rerun=str(rerun).lower()))
    return path


def _cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gelstream", *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def _kill_stage_when(out: Path, stage: str, rows: int, proc: subprocess.Popen, timeout_s: float = 60) -> int:
    """SIGKILL a pipeline's ``stage`` once run.h5 holds ``rows`` pairs; returns the rows seen then."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and proc.poll() is None:
        n = pairs_in(out)
        if n >= rows:
            pid = int(re.search(rf"started {stage} pid (\d+)", (out / "run.log").read_text()).group(1))
            os.kill(pid, signal.SIGKILL)
            return n
        time.sleep(0.02)
    raise AssertionError(f"the run never reached {rows} pairs (rc {proc.poll()})")


def _assert_same(a: Path, b: Path) -> dict:
    res = compare(a, b)
    worst = {g: d for g, (d, _) in res["groups"].items()}
    assert all(d == 0.0 for d in worst.values()), res["groups"]
    assert res["events"]["mismatched_rows"] == 0 and res["events"]["max_time_diff"] == 0.0, res["events"]
    return res


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The scene run once without interruption: its out folder."""
    folder = tmp_path_factory.mktemp("reference")
    out = folder / "out"
    summary = Pipeline(load_scene(_scene(folder)), out).run(handle_signals=False)
    assert summary["run_stop"]["reason"] == "completed"
    return out


def test_an_aggregator_killed_mid_run_resumes_to_the_uninterrupted_run(tmp_path, reference):
    """kill -9 the aggregator at about a third of the run; --resume: every dataset and event equals the reference."""
    scene = _scene(tmp_path, rerun=True)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL)
    try:
        seen = _kill_stage_when(out, "aggregator", 12, proc)
        output, _ = proc.communicate(timeout=60)
    finally:
        stop(proc)
    assert proc.returncode != 0 and "aggregator: exited with status -9" in output
    assert "--resume continues the run" in output
    assert seen < 39
    rec = inspect_run(out / "run.h5")
    assert rec.flagged  # the dead writer left the file open: no h5clear needed
    assert rec.run_stop is None and 12 <= rec.pair_rows < 39
    first_rrd = out / "run.rrd"
    assert first_rrd.exists()

    res = _cli("run", str(scene), "--out", str(out), "--no-progress", "--resume")
    assert res.returncode == 0, res.stdout + res.stderr
    h5 = read_h5(out / "run.h5")
    assert h5["attrs"]["run_stop"]["reason"] == "completed"
    history = h5["attrs"]["resume_history"]
    assert len(history) == 1 and history[0]["previous_end"] == "writer killed (file left open)"
    assert history[0]["pairs_kept"] == h5["attrs"]["run_stop"]["counts"]["resume_pairs_kept"] >= 12
    _assert_same(reference / "run.h5", out / "run.h5")
    # the interrupted recording is kept; the new one shows the whole run (the kept part replayed into it)
    assert (out / "run.rrd.before-resume-1").exists()
    assert read_rrd(out / "run.rrd")["rows"]["/camera/image"] == 40
    log = (out / "run.log").read_text()
    assert "resuming run.h5 after frame" in log and "largest metric difference from the file 0" in log


@pytest.mark.slow
def test_stages_started_alone_resume_a_killed_aggregators_run(tmp_path, reference):
    """As on several hosts: `gelstream aggregator --resume` and `gelstream source --resume-from DIR/run.h5`."""
    scene = _scene(tmp_path)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out), "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    try:
        _kill_stage_when(out, "aggregator", 8, proc)
        proc.wait(timeout=60)
    finally:
        stop(proc)
    assert inspect_run(out / "run.h5").flagged
    eps = default_endpoints(transport="tcp").as_arg()
    log = tmp_path / "stages.log"
    agg = gelstream("aggregator", "--scene", str(scene), "--endpoints", eps, "--out", str(out), "--resume", log=log)
    src = gelstream("source", "--scene", str(scene), "--endpoints", eps, "--resume-from", str(out / "run.h5"), log=log)
    wrk = gelstream("worker", "--scene", str(scene), "--endpoints", eps, log=log)
    try:
        assert agg.wait(timeout=90) == 0, log.read_text()[-2000:]
        src.wait(timeout=10)
        wrk.wait(timeout=10)
    finally:
        stop(agg, src, wrk)
    assert read_h5(out / "run.h5")["attrs"]["run_stop"]["reason"] == "completed"
    _assert_same(reference / "run.h5", out / "run.h5")


def test_resume_refuses_what_it_cannot_continue_and_touches_nothing(tmp_path, reference):
    run = tmp_path / "run"
    shutil.copytree(reference, run)
    digest = hashlib.sha256((run / "run.h5").read_bytes()).hexdigest()
    scene = _scene(tmp_path)
    res = _cli("run", str(scene), "--out", str(tmp_path / "empty"), "--resume")
    assert res.returncode == 2 and "does not exist: nothing to resume" in res.stderr
    res = _cli("run", str(scene), "--out", str(run), "--resume")
    assert res.returncode == 2 and "is complete" in res.stderr, res.stderr
    other = _scene(tmp_path, n_frames=41, name="other.toml")
    res = _cli("run", str(other), "--out", str(run), "--resume")
    assert res.returncode == 2 and "source.n_frames: recorded 40, given 41" in res.stderr, res.stderr
    res = _cli("run", str(scene), "--out", str(run), "--resume", "--overwrite")
    assert res.returncode == 2 and "--resume" in res.stderr and "--overwrite" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert hashlib.sha256((run / "run.h5").read_bytes()).hexdigest() == digest
    assert not list(run.glob("*.before-resume-*"))


WRITER = """
import sys, time
from pathlib import Path
import numpy as np
from gelstream.analysis.vectorfield import VectorField
from gelstream.stream.frame import Frame
from gelstream.stream.results import PairResult
from gelstream.stream.scene import load_scene
from gelstream.stream.sinks.hdf5_sink import Hdf5Sink

scene = load_scene(sys.argv[1])
sink = Hdf5Sink(Path(sys.argv[2]), scene, run_id="r", versions={{}}, overwrite=False, has_truth=False,
                frame_shape=(32, 48), frame_dtype="uint16")
x, y = np.arange(8, 48, 16, dtype=np.float32), np.arange(8, 32, 16, dtype=np.float32)
for i in range({n}):
    sink.write_frame(Frame(index=i, time_s=float(i), image=np.full((32, 48), i, np.uint16)))
    if i:
        u = np.full((y.size, x.size), 0.1 * i, np.float32)
        sink.write_result(PairResult(index=i, time_s=float(i), metrics={{"hencky_areal": -0.01 * i}},
                          field=VectorField(x=x, y=y, u=u, v=-u, valid=np.ones(u.shape, bool),
                                            quality=np.ones(u.shape, np.float32))))
sink.write_frame(Frame(index={n}, time_s={n}.0, image=np.full((32, 48), {n}, np.uint16)))  # its pair never comes
print("ready", flush=True)
time.sleep(60)
"""


def test_a_file_left_open_by_a_killed_writer_is_cut_to_its_complete_rows_and_appended_to(tmp_path):
    """A writer killed between a frame and its pair: the frame row is cut, the file opens for writing again."""
    from gelstream.analysis.vectorfield import VectorField
    from gelstream.stream.frame import Frame
    from gelstream.stream.results import PairResult
    from gelstream.stream.sinks.hdf5_sink import Hdf5Sink

    scene_path = write_scene(tmp_path, n_frames=20, height=32, width=48, rerun=False)
    h5 = tmp_path / "run.h5"
    n = 9
    child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(WRITER.format(n=n)), str(scene_path), str(h5)],
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        child.kill()
        child.wait(timeout=10)
    finally:
        stop(child)
        child.stdout.close()
    with pytest.raises(OSError, match="already open for write"):
        h5py.File(h5, "r+")
    rec = inspect_run(h5)
    assert rec.flagged
    assert rec.found == {"frames": n + 1, "pairs": n - 1, "events": 0}
    assert rec.frame_rows == n and rec.pair_rows == n - 1 and rec.last_frame == n - 1
    assert rec.dropped == {"frames": 1, "pairs": 0, "events": 0}
    ready = prepare_resume(rec)
    assert not ready.flagged and ready.frame_rows == n and not any(ready.dropped.values())
    assert not list(tmp_path.glob("*.resume-tmp"))
    sink = Hdf5Sink.reopen(h5, load_scene(scene_path), has_truth=False)
    x, y = np.arange(8, 48, 16, dtype=np.float32), np.arange(8, 32, 16, dtype=np.float32)
    u = np.full((y.size, x.size), 0.5, np.float32)
    sink.write_frame(Frame(index=n, time_s=float(n), image=np.full((32, 48), 77, np.uint16)))
    sink.write_result(PairResult(index=n, time_s=float(n), metrics={"hencky_areal": 1.5},
                                 field=VectorField(x=x, y=y, u=u, v=u, valid=np.ones(u.shape, bool),
                                                   quality=np.ones(u.shape, np.float32))))
    sink.close({"reason": "completed"})
    out = read_h5(h5)
    np.testing.assert_array_equal(out["frames"]["index"], np.arange(1, n + 1))
    np.testing.assert_array_equal(out["frames"]["uncaging_signal_index"], np.arange(n + 1))
    np.testing.assert_allclose(out["metrics"]["hencky_areal"], [*(-0.01 * np.arange(1, n)), 1.5])
    np.testing.assert_allclose(out["piv"]["u"][:, 0, 0], [*(0.1 * np.arange(1, n)), 0.5], rtol=1e-6)
    with h5py.File(h5, "r") as f:
        assert f["frames/image"].shape[0] == n + 1 and f["frames/image"][n].max() == 77
        assert f["frames/image"][n - 1].max() == n - 1
    assert out["attrs"]["run_stop"]["reason"] == "completed"


def _tiff(path: Path, n: int = 30, seed: int = 7) -> Path:
    import tifffile

    from gelstream.acquisition.synthetic import SyntheticSource
    from gelstream.stream.scene import SyntheticSourceConfig

    cfg = SyntheticSourceConfig(kind="synthetic", motion="free", n_frames=n, height_px=80, width_px=96, seed=seed)
    frames = np.stack([f.image for f in SyntheticSource(cfg, interval_s=1.0)])
    tifffile.imwrite(path, frames, imagej=True, metadata={"axes": "TYX", "finterval": 2.0})
    return path


REPLAY_SCENE = """\
schema_version = 1
name = "replay-resume"
[source]
kind = "tiff"
path = "unused.tif"
[piv]
preset = "fast"
use_predictor = false
[outputs]
rerun = false
[stream]
heartbeat_s = 0.2
peer_timeout_s = 1.5
block_pairs = 1
"""


def test_a_killed_source_ends_source_lost_and_a_tiff_replay_resumes_at_the_next_frame(tmp_path):
    rec = _tiff(tmp_path / "rec.tif")
    scene = tmp_path / "replay.toml"
    scene.write_text(REPLAY_SCENE)
    ref = tmp_path / "ref"
    res = _cli("replay", str(rec), "--scene", str(scene), "--out", str(ref), "--max-speed", "--no-progress")
    assert res.returncode == 0, res.stdout + res.stderr
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "replay", str(rec), "--scene", str(scene),
                             "--out", str(out), "--speed", "8", "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL)
    try:
        _kill_stage_when(out, "source", 6, proc)
        output, _ = proc.communicate(timeout=60)
    finally:
        stop(proc)
    assert "source_lost" in output
    first = read_h5(out / "run.h5")
    assert first["attrs"]["run_stop"]["reason"] == "source_lost"  # closed, valid
    kept = len(first["frames"]["index"])
    assert 6 <= kept < 29
    original = rec.read_bytes()
    _tiff(rec, seed=8)  # another recording at the same path: refused, nothing touched
    res = _cli("replay", str(rec), "--scene", str(scene), "--out", str(out), "--max-speed", "--resume")
    assert res.returncode == 2 and f"frame {kept} of {rec.resolve()} is not the frame {kept} recorded" in res.stderr, \
        res.stderr
    assert read_h5(out / "run.h5")["attrs"]["run_stop"]["reason"] == "source_lost"
    rec.write_bytes(original)
    res = _cli("replay", str(rec), "--scene", str(scene), "--out", str(out), "--max-speed", "--no-progress",
               "--resume")
    assert res.returncode == 0, res.stdout + res.stderr
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    assert doc["reason"] == "completed" and doc["gaps"] == []
    assert h5["attrs"]["resume_history"][0]["previous_end"] == "source_lost"
    # the resumed source read only the frames after the last recorded one
    assert doc["counts"]["source_frames"] == 30 - (kept + 1)
    _assert_same(ref / "run.h5", out / "run.h5")
    # gelstream batch --resume (the dask task, here in-process): a complete recording is not run again
    from gelstream.commands._batch import analyse_recording, plan_recordings

    shutil.copytree(out, tmp_path / "batch" / "rec")
    (plan,) = plan_recordings([rec], tmp_path / "batch", resume=True)  # no "already exists" refusal
    row = analyse_recording(plan, scene_path=str(scene), resume=True)
    assert row["status"] == "completed" and row["resumed"] == "complete" and row["pairs"] == 29
    assert read_h5(tmp_path / "batch" / "rec" / "run.h5")["attrs"]["resume_history"] == h5["attrs"]["resume_history"]


def test_a_run_that_lost_every_worker_resumes_to_the_uninterrupted_run(tmp_path, reference):
    """SIGKILL the only worker: the run ends worker_lost (its frames recorded alone); --resume analyses them."""
    scene = _scene(tmp_path)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, stdin=subprocess.DEVNULL)
    try:
        _kill_stage_when(out, "worker-0", 10, proc)
        output, _ = proc.communicate(timeout=60)
    finally:
        stop(proc)
    first = read_h5(out / "run.h5")
    # the source reads on without workers and records the last frames alone: never 'completed' (issue 14)
    assert first["attrs"]["run_stop"]["reason"] == "worker_lost" and proc.returncode == 3, output
    assert len(first["frames"]["index"]) < 39 and first["frames"]["n_images"] > len(first["frames"]["index"]) + 1
    res = _cli("run", str(scene), "--out", str(out), "--no-progress", "--resume")
    assert res.returncode == 0, res.stdout + res.stderr
    h5 = read_h5(out / "run.h5")
    assert h5["attrs"]["resume_history"][0]["previous_end"] == first["attrs"]["run_stop"]["reason"]
    _assert_same(reference / "run.h5", out / "run.h5")


def test_a_worker_started_again_joins_and_the_run_goes_on(tmp_path):
    """SIGKILL the only worker; `gelstream worker --endpoints ...` started again joins before it is declared
    dead: the run completes with every pair analysed, the dead worker's pairs re-sent to the new one."""
    # the new worker must be up before the old one is declared dead (its start-up takes seconds on a loaded machine)
    path = write_scene(tmp_path, n_frames=200, pacing="realtime", interval_s=0.05, rerun=False, peer_timeout_s=8.0)
    st = Stages(tmp_path, path, ["w1"], transport="tcp")
    out, log = st.out, st.log
    try:
        wait_for(lambda: pairs_in(out) >= 20, timeout_s=60, what="20 pairs")
        st.kill("w1")
        st.add_worker("w2")
        st.wait_end()
    finally:
        st.stop_all()
    h5 = read_h5(out / "run.h5")
    doc = h5["attrs"]["run_stop"]
    c = doc["counts"]
    assert doc["reason"] == "completed" and doc["gaps"] == [], doc
    assert c["workers_lost"] == 1
    assert c["frames_sent"] == c["frames_recorded"] == h5["frames"]["n_images"] == 200
    assert c["results"] == 199 and c.get("frames_alone", 0) == 0
    np.testing.assert_array_equal(h5["frames"]["index"], np.arange(1, 200))
    text = log.read_text()
    assert re.search(r"w2 stopped.*'pairs_done': (\d+)", text)


def test_a_resume_is_refused_while_a_run_holds_the_folder(tmp_path):
    path = write_scene(tmp_path, n_frames=400, pacing="realtime", interval_s=0.05, rerun=False)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "run", str(path), "--out", str(out), "--no-progress"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL)
    try:
        wait_for(lambda: pairs_in(out) >= 2, timeout_s=60, what="the first pairs")
        res = _cli("run", str(path), "--out", str(out), "--resume")
        assert res.returncode == 2 and "in use by a running gelstream run" in res.stderr, res.stderr
        assert proc.poll() is None  # the live run goes on
    finally:
        stop(proc)


@pytest.mark.parametrize(("rows", "lone", "block", "kept"), [
    (20, (), 8, 17),  # seqs 17..24 are block 2: restart at its first pair, seq 17
    (17, (), 8, 17),  # already at a block start
    (9, (), 8, 9),
    (5, (), 8, 1),  # inside the first block: only the first frame is kept
    (20, (), 1, 20),  # blocks of one pair: nothing more to cut
    (20, (16, 17, 18, 19), 1, 16),  # frames no worker analysed after the last pair: cut, analysed again
    (20, (16,), 8, 9),  # the block cut keeps a lone frame last: back to the last pair, then to its block start
    (1, (), 8, 1),
    (0, (), 8, 0),
])
def test_the_kept_prefix_ends_at_a_block_start_after_a_pair(rows, lone, block, kept):
    """Seq = frame row; pairs are dealt in blocks 1 + k*B .. (k+1)*B whose first pair runs without predictor."""
    from gelstream.stream.resume import Recorded

    is_pair = np.array([0 < r and r not in lone for r in range(rows)], bool)
    event_at = np.array([0, 2 * 8, 2 * 19])  # emitted at frames 0, 16, 38 (frame = 2 x row)
    rec = Recorded(path=Path("x"), attrs={}, flagged=False, frame_index=np.arange(rows) * 2, is_pair=is_pair,
                   pair_rows=int(is_pair.sum()), event_rows=int((event_at <= 2 * (rows - 1)).sum()),
                   found={"frames": rows, "pairs": 0, "events": 3}, time_origin_s=0.0, event_at=event_at)
    cut = rec.cut_to_block(block)
    assert cut.frame_rows == kept == cut.next_seq
    assert cut.pair_rows == int(is_pair[:kept].sum())
    assert cut.event_rows == sum(1 for at in (0, 16, 38) if kept and at <= 2 * (kept - 1))
    assert kept == 0 or kept == 1 or cut.is_pair[-1]
