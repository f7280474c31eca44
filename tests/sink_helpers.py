"""Shared by the sink tests: a small scene, deterministic pair results, a writer run in a subprocess."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from gelstream.analysis.events import Event
from gelstream.analysis.vectorfield import VectorField
from gelstream.stream.frame import Frame
from gelstream.stream.results import PairResult
from gelstream.stream.scene import Scene, scene_from_dict

GRID_X = np.arange(8.0, 64.0, 16.0)  # 4 columns
GRID_Y = np.arange(8.0, 48.0, 16.0)  # 3 rows


def make_scene(*, n_frames: int = 8, detach_frame: int = 5, **outputs: Any) -> Scene:
    """A synthetic pinned-detach scene on a 48 x 64 frame; ``outputs`` override the outputs section."""
    return scene_from_dict(
        {
            "name": "sink-test",
            "source": {"kind": "synthetic", "n_frames": n_frames, "height_px": 48, "width_px": 64,
                       "motion": "pinned-detach", "detach_frame": detach_frame, "seed": 2},
            "interval_s": 2.0,
            "uncaging_time_s": 4.0,
            "outputs": {"rerun_image_downsample": 2, **outputs},
        }
    )  # fmt: skip


def expected_u(i: int) -> np.ndarray:
    """The PIV u written for pair ``i`` (a known affine field plus the pair index)."""
    yy, xx = np.meshgrid(GRID_Y, GRID_X, indexing="ij")
    return (0.01 * i * (xx - 32.0) + 0.001 * yy).astype(np.float32)


def make_result(i: int, *, truth: dict[str, Any] | None = None, metrics: dict[str, float] | None = None,
                maps: dict[str, np.ndarray] | None = None) -> PairResult:  # fmt: skip
    """Pair result ``i`` with values every test can recompute."""
    ny, nx = len(GRID_Y), len(GRID_X)
    valid = np.ones((ny, nx), bool)
    valid[0, i % nx] = False
    field = VectorField(x=GRID_X, y=GRID_Y, u=expected_u(i), v=-expected_u(i), valid=valid,
                        quality=np.full((ny, nx), 1.0 + i, np.float32))  # fmt: skip
    if metrics is None:
        metrics = {"hencky_areal": -0.001 * i, "valid_fraction": float(valid.mean()), "q_abs": 0.1 * i}
    if maps is None:
        maps = {"strain_xx": np.full((ny, nx), 0.5 * i, np.float32), "mask": valid.copy()}
    return PairResult(index=i, time_s=2.0 * i - 4.0, field=field, metrics=metrics, maps=maps,
                      truth=truth or {})  # fmt: skip


def make_frame(i: int) -> Frame:
    """A raw 48 x 64 uint16 frame whose pixel (0, 0) holds ``i``."""
    img = np.random.default_rng(i).integers(0, 4000, (48, 64), dtype=np.uint16)
    img[0, 0] = i
    return Frame(index=i, time_s=2.0 * i - 4.0, image=img, wall_time=time.time())


def write_run(out_dir: str, n_pairs: int, pause_s: float, wait_for: str = "") -> None:
    """Write frames, results and one event slowly, announcing each pair on stdout (for subprocess tests).

    With ``wait_for``, pause after the first pair until that file exists (at most 30 s).
    """
    from gelstream.stream.sinks import open_sinks

    scene = make_scene(n_frames=n_pairs + 1, rerun=False)
    (sink,) = open_sinks(Path(out_dir), scene, run_id="swmr", versions={}, overwrite=False, has_truth=False)
    sink.write_frame(make_frame(0))
    for i in range(1, n_pairs + 1):
        sink.write_frame(make_frame(i))
        sink.write_result(make_result(i))
        if i == 2:
            sink.write_event(Event("stall_end", 2, 0.0, 0.5, "test"))
        print(f"pair {i}", flush=True)
        if i == 1 and wait_for:
            deadline = time.monotonic() + 30.0
            while not Path(wait_for).exists() and time.monotonic() < deadline:
                time.sleep(0.01)
        time.sleep(pause_s)
    sink.close({"reason": "completed"})
    print("closed", flush=True)


if __name__ == "__main__":
    write_run(sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), *sys.argv[4:5])
