"""Nothing is written into the installed package at run time, and numba's cache is reused.

Each check runs in a fresh interpreter (numba reads its cache folder when it is
first imported) with its own ``XDG_CACHE_HOME``/``NUMBA_CACHE_DIR``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

import gelstream
from gelstream.stream.stage_fork import START_ENV

PACKAGE_DIRS = [Path(p) for p in gelstream.__path__] + [
    Path(__import__(f"gelstream.{sub}", fromlist=["x"]).__file__).parent for sub in ("analysis", "sim")
]

PROBE = """
import json, sys
import numpy as np
from gelstream.analysis import kernels
img = kernels.synth_splat_gaussians((16, 16), np.array([8.0]), np.array([7.5]), np.array([1.0]), 1.2)
s = kernels._synth_splat.stats
print(json.dumps({"hits": sum(s.cache_hits.values()), "misses": sum(s.cache_misses.values()),
                  "cache_dir": __import__("os").environ["NUMBA_CACHE_DIR"], "sum": float(img.sum())}))
"""


def _probe(env_overrides: dict[str, str], *, drop: tuple[str, ...] = ()) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(env_overrides)
    out = subprocess.run([sys.executable, "-P", "-c", PROBE], env=env, capture_output=True, text=True,
                         timeout=240, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _cache_files(folder: Path, *, newer_than: float) -> list[Path]:
    return [p for p in folder.rglob("*") if p.suffix in (".nbi", ".nbc") and p.stat().st_mtime >= newer_than]


def test_numba_cache_goes_to_the_user_cache_and_is_reused(tmp_path):
    start = time.time() - 1.0
    env = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    first = _probe(env, drop=("NUMBA_CACHE_DIR",))
    expected = tmp_path / "xdg" / "gelstream" / "numba"
    assert Path(first["cache_dir"]) == expected
    assert abs(first["sum"] - 1.0) < 1e-3  # the kernel really ran
    assert _cache_files(expected, newer_than=start), "no compiled kernel was cached in the user cache folder"
    for folder in PACKAGE_DIRS:
        assert _cache_files(folder, newer_than=start) == [], f"numba wrote into the package folder {folder}"
    second = _probe(env, drop=("NUMBA_CACHE_DIR",))
    assert second["hits"] >= 1 and second["misses"] == 0, f"second run recompiled: {second}"


def test_numba_cache_dir_set_by_the_user_is_respected(tmp_path):
    custom = tmp_path / "my-numba-cache"
    start = time.time() - 1.0
    got = _probe({"NUMBA_CACHE_DIR": str(custom), "XDG_CACHE_HOME": str(tmp_path / "unused")})
    assert Path(got["cache_dir"]) == custom
    assert _cache_files(custom, newer_than=start)
    assert not (tmp_path / "unused" / "gelstream").exists()


def test_unwritable_user_cache_falls_back_to_a_temp_folder(tmp_path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the cache root would be")
    got = _probe({"XDG_CACHE_HOME": str(blocker)}, drop=("NUMBA_CACHE_DIR",))
    assert "gelstream-numba-" in Path(got["cache_dir"]).name
    assert Path(got["cache_dir"]).is_dir()


PARENT = """
import os, sys
import gelstream  # the copy under test, imported before the stages' path is spoiled
os.environ["PYTHONPATH"] = sys.argv[1]
from gelstream.cli import main
sys.exit(main(sys.argv[2:]))
"""


def _run_with_stages_seeing(shadow: Path, tmp_path: Path) -> subprocess.CompletedProcess:
    from gelstream.tests.stream_helpers import write_scene

    scene = write_scene(tmp_path, n_frames=4, rerun=False)
    # spawned stages: a forked stage runs the supervisor's own modules and cannot meet another copy
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"}, START_ENV: "spawn"}
    return subprocess.run([sys.executable, "-P", "-c", PARENT, str(shadow), "run", str(scene), "--out",
                           str(tmp_path / "out")],
                          env=env, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


def _the_one_error_line(proc: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("gelstream")]
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, proc.stderr
    return lines[0]


def test_a_stage_that_finds_another_gelstream_copy_stops_with_one_line(tmp_path):
    other = tmp_path / "old-checkout" / "gelstream"
    other.mkdir(parents=True)
    (other / "__init__.py").write_text('__version__ = "0.0.1-old"\n')
    (other / "__main__.py").write_text((Path(gelstream.__file__).parent / "__main__.py").read_text())
    line = _the_one_error_line(_run_with_stages_seeing(other.parent, tmp_path))
    assert line.startswith("gelstream: error: ") and str(other) in line
    assert str(Path(gelstream.__file__).resolve().parent) in line and "PYTHONPATH" in line
    assert not (tmp_path / "out" / "run.h5").exists()


def test_a_leftover_namespace_folder_is_named_with_the_fix(tmp_path):
    """The failure newcomers hit: ``pip install .``, a run, then ``pip install -e .`` left site-packages/gelstream/."""
    if "site-packages" in str(Path(gelstream.__file__).resolve()):
        pytest.skip("a regular install always wins over a namespace folder; this needs the editable install CI uses")
    stray = tmp_path / "site" / "gelstream"
    (stray / "analysis" / "__pycache__").mkdir(parents=True)
    (stray / "analysis" / "__pycache__" / "kernels._synth_splat-20.py311.nbi").write_bytes(b"\0")
    line = _the_one_error_line(_run_with_stages_seeing(stray.parent, tmp_path))
    assert "namespace package" in line and str(stray) in line and "rm -r" in line
