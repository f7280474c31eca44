"""``gelstream batch`` on dask.distributed: a LocalCluster of 2 workers over real recordings, compared
with plain ``gelstream replay`` runs of the same files; naming and output checks without a cluster."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import tifffile

from gelstream.acquisition.synthetic import SyntheticSource
from gelstream.commands._batch import Recording, plan_recordings, run_batch
from gelstream.errors import ConfigError, OutputExistsError
from gelstream.stream.scene import SyntheticSourceConfig
from gelstream.tests.stream_helpers import write_scene

# a venv made before dask[distributed] became a dependency lacks it: say how to fix it, do not fail 4 ways
pytest.importorskip("distributed", reason="dask[distributed] is a dependency now: rerun pip install -e '.[test]'")


def write_tiff_recording(path: Path, *, seed: int, n_frames: int = 10, height: int = 80, width: int = 96) -> Path:
    """A single-channel ImageJ TIFF (TYX, 2 s interval) of a synthetic free gel contracting."""
    cfg = SyntheticSourceConfig(kind="synthetic", motion="free", n_frames=n_frames, height_px=height, width_px=width,
                                seed=seed, gel_width_px=width - 16, gel_height_px=height - 16,
                                strain_rate_per_frame=0.01)
    frames = np.stack([f.image for f in SyntheticSource(cfg, interval_s=2.0)])
    tifffile.imwrite(path, frames, imagej=True, metadata={"axes": "TYX", "finterval": 2.0})
    return path


def _datasets(path: Path, group: str) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        return {name: f[group][name][()] for name in f[group]}


def _cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gelstream", *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def test_batch_on_two_workers_equals_replay_and_reports_failures(tmp_path):
    """3 TIFF recordings, a synthetic scene file (a sweep's element), a broken TIFF and a live folder-watch
    scene on a LocalCluster of 2 workers: 4 completed, each written where it belongs, the two bad ones
    reported (exit 3) without stopping the others; a recording's /metrics and /piv equal those of a plain
    ``gelstream replay`` of the same file."""
    rec = tmp_path / "rec"
    rec.mkdir()
    paths = [write_tiff_recording(rec / f"gel{i}.tif", seed=20 + i) for i in range(3)]
    sweep = write_scene(rec, n_frames=8, name="sweep.toml")
    broken = rec / "broken.tif"
    broken.write_bytes(b"this is no TIFF")
    live = rec / "live.toml"
    live.write_text('schema_version = 1\ninterval_s = 1.0\n[source]\nkind = "folder_watch"\npath = "."\n')
    out = tmp_path / "batch"
    proc = _cli("batch", *map(str, [*paths, sweep, broken, live]), "--out", str(out), "--workers", "2",
                "--no-progress")
    assert proc.returncode == 3, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    names = {"gel0", "gel1", "gel2", "sweep", "broken", "live"}
    rows = {ln.split()[0]: ln.split() for ln in lines if ln.split() and ln.split()[0] in names}
    assert {k: v[1] for k, v in rows.items()} == {**{f"gel{i}": "completed" for i in range(3)},
                                                  "sweep": "completed", "broken": "FAILED", "live": "FAILED"}
    assert all(rows[f"gel{i}"][2:4] == ["10", "9"] for i in range(3))  # frames recorded, pairs analysed
    assert rows["sweep"][2:4] == ["8", "7"]
    assert "not a readable TIFF" in proc.stdout and "folder-watch" in proc.stdout
    assert "broken" in proc.stderr and "live" in proc.stderr  # said as they failed, too
    assert "4 of 6 recording(s) completed" in proc.stdout
    # the report inputs: one ready command naming every run.h5 written
    report = next(ln for ln in lines if ln.strip().startswith("gelstream report "))
    expected = [str(out / n / "run.h5") for n in ("gel0", "gel1", "gel2", "sweep")]
    assert report.split()[2:6] == expected and report.split()[6] == "--out"
    assert all(Path(p).is_file() and Path(p).with_suffix(".rrd").is_file() for p in expected)
    assert not (out / "broken" / "run.h5").exists() and not (out / "live" / "run.h5").exists()
    # each pipeline ran inside a dask worker process (daemonic: subprocess children are allowed), and
    # both workers took recordings
    index = json.loads(next(out.glob("batch-*.json")).read_text())
    done = [r for r in index["recordings"] if r["status"] == "completed"]
    assert len(done) == 4 and all(r["daemonic_worker"] is True for r in done)
    assert len({r["pid"] for r in done}) == 2
    # the batch's result equals a plain replay of the same file
    plain = tmp_path / "plain"
    rep = _cli("replay", str(paths[2]), "--out", str(plain), "--max-speed")
    assert rep.returncode == 0, rep.stderr[-3000:]
    for group in ("metrics", "piv"):
        got, want = _datasets(out / "gel2" / "run.h5", group), _datasets(plain / "run.h5", group)
        assert set(got) == set(want) and len(want) >= 4, group
        for name in want:
            np.testing.assert_allclose(got[name], want[name], rtol=1e-6, atol=1e-9, equal_nan=True,
                                       err_msg=f"/{group}/{name}")
    # a second batch into the same folder refuses before starting anything, naming the fix
    again = _cli("batch", str(paths[0]), "--out", str(out), "--no-progress")
    assert again.returncode == 2 and "--overwrite" in again.stderr and "gel0" in again.stderr


def test_batch_sends_tasks_to_an_existing_scheduler_and_reports_each_failure(tmp_path):
    """A scheduler given by its address (here a LocalCluster's) gets the tasks; recordings that cannot run
    (a missing file, a live scene) come back as failed rows naming the problem, one per recording."""
    from distributed import Client, LocalCluster

    live = tmp_path / "live.toml"
    live.write_text('schema_version = 1\ninterval_s = 1.0\n[source]\nkind = "folder_watch"\npath = "."\n')
    recs = plan_recordings([tmp_path / "missing.tif", live], tmp_path / "out")
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        rows = run_batch(recs, scheduler=cluster.scheduler_address, progress=False)
        with Client(cluster) as client:
            worker_pids = set(client.run(os.getpid).values())
    assert [r["status"] for r in rows] == ["failed", "failed"]
    assert "missing.tif" in rows[0]["error"] and "folder-watch" in rows[1]["error"]
    assert {r["pid"] for r in rows} <= worker_pids and os.getpid() not in worker_pids  # run there, not here


def test_an_unreachable_scheduler_is_a_clear_error(tmp_path):
    from gelstream.stream.sockets import free_tcp_port

    recs = plan_recordings([tmp_path / "x.tif"], tmp_path / "out")
    with pytest.raises(ConfigError, match=r"--scheduler.*dask scheduler"):
        run_batch(recs, scheduler=f"tcp://127.0.0.1:{free_tcp_port()}", progress=False, connect_timeout_s=2)


def test_plan_names_outputs_uniquely_and_refuses_to_overwrite(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    recs = plan_recordings([a / "gel.ome.tif", b / "gel.tif", a, tmp_path / "s.toml"], tmp_path / "out")
    assert [r.name for r in recs] == ["gel", "gel-2", "a", "s"]
    assert [r.kind for r in recs] == ["tiff", "tiff", "tiff", "scene"]
    assert recs[1] == Recording(name="gel-2", path=str(b / "gel.tif"), kind="tiff",
                                out_dir=str((tmp_path / "out" / "gel-2").resolve()))
    (tmp_path / "out" / "gel-2").mkdir(parents=True)
    (tmp_path / "out" / "gel-2" / "run.h5").write_bytes(b"")
    with pytest.raises(OutputExistsError, match=re.escape(str(b / "gel.tif"))):
        plan_recordings([a / "gel.tif", b / "gel.tif"], tmp_path / "out")
    assert len(plan_recordings([a / "gel.tif", b / "gel.tif"], tmp_path / "out", overwrite=True)) == 2
    with pytest.raises(ConfigError, match="PATHS"):
        plan_recordings([], tmp_path / "out")


@pytest.mark.slow
def test_ctrl_c_stops_a_batch_with_closed_files_and_no_stage_left(tmp_path):
    """SIGINT to the batch's process group mid-run: exit 130, every stage of every running pipeline gone,
    each run.h5 closed with run_stop 'interrupted'. Slow: two 200-frame pipelines must be under way."""
    import signal
    import time

    from gelstream.stream.sinks.readback import read_h5
    from gelstream.tests.stream_helpers import pid_alive, wait_for

    paths = [write_tiff_recording(tmp_path / f"long{i}.tif", seed=40 + i, n_frames=200) for i in range(2)]
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "gelstream", "batch", *map(str, paths), "--out", str(out),
                             "--workers", "2", "--no-progress"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, stdin=subprocess.DEVNULL)
    try:
        wait_for(lambda: all((out / f"long{i}" / "run.h5").exists() for i in range(2)), timeout_s=120,
                 what="both pipelines writing")
        time.sleep(2.0)
        logs = [(out / f"long{i}" / "run.log").read_text() for i in range(2)]
        pids = [int(p) for text in logs for p in re.findall(r"started \S+ pid (\d+)", text)]
        assert len(pids) == 6
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err
    wait_for(lambda: not [p for p in pids if pid_alive(p)], timeout_s=10, what="every stage gone")
    for i in range(2):
        h5 = read_h5(out / f"long{i}" / "run.h5")
        doc = h5["attrs"]["run_stop"]
        assert doc["reason"] == "interrupted"
        assert 0 < h5["frames"]["n_images"] == doc["counts"]["frames_recorded"] < 200
