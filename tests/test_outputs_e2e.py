"""A short demo run through the real pipeline: run.h5 read by the HDF5 1.10 tools, self-described, run.rrd compact.

One run (the embedded demo scene cut to 14 frames) is shared by the tests of this module.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from gelstream.stream.scene import builtin_scene_path
from gelstream.stream.sinks.hdf5_sink import HDF5_SCHEMA_VERSION
from gelstream.stream.sinks.outputs_table import TABLE, attributes
from gelstream.stream.sinks.readback import open_live

N_FRAMES = 14
HDF5_TOOLS = "hdf5-tools"  # Debian package of h5dump and h5ls (1.10 on Debian 12)


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("demo15")
    text = builtin_scene_path("demo").read_text()
    text = text.replace("n_frames = 60", f"n_frames = {N_FRAMES}").replace("detach_frame = 30", "detach_frame = 7")
    scene = folder / "demo-short.toml"
    scene.write_text(text)
    out = folder / "out"
    proc = subprocess.run([sys.executable, "-m", "gelstream", "run", str(scene), "--out", str(out), "--no-progress"],
                          capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def _datasets(f: h5py.File) -> dict[str, h5py.Dataset]:
    found: dict[str, h5py.Dataset] = {}
    f.visititems(lambda name, obj: found.__setitem__(name, obj) if isinstance(obj, h5py.Dataset) else None)
    return found


def test_every_dataset_has_the_tables_units_and_description(demo_run):
    with h5py.File(demo_run / "run.h5", "r") as f:
        datasets = _datasets(f)
        assert {"frames/time_s", "piv/u", "metrics/q_abs", "maps/gel_mask", "events"} <= set(datasets)
        for name, ds in datasets.items():
            if name.startswith("truth/") and name not in TABLE:
                continue  # extra truth scalars of a simulated source are described generically
            assert name in TABLE, f"{name} is missing from stream/sinks/outputs_table.py"
            want = attributes(name)
            assert {k: ds.attrs[k] for k in want} == want, name
        codes = json.loads(f["metrics/phase"].attrs["codes"])
        assert codes == {"0": "lag", "1": "contraction", "2": "stationary"}
        assert set(np.unique(f["metrics/phase"][()][np.isfinite(f["metrics/phase"][()])])) <= {0.0, 1.0, 2.0}


def test_root_attributes_carry_the_physics_and_the_software(demo_run):
    with h5py.File(demo_run / "run.h5", "r") as f:
        a = f.attrs
        assert a["schema_version"] == HDF5_SCHEMA_VERSION
        assert a["pixel_size_um"] == 0.65 and a["interval_s"] == 2.0 and a["uncaging_time_s"] == 10.0  # demo.toml
        assert "scene" in a["uncaging_time_from"]
        piv = json.loads(a["piv_settings"])
        assert piv["preset"] == "balanced" and piv["windows"]
        assert json.loads(a["piv_settings_used"])
        versions = json.loads(a["versions"])
        assert {"gelstream", "numpy", "h5py", "rerun-sdk"} <= set(versions)
        assert a["hdf5_library"] == h5py.version.hdf5_version
        if shutil.which("git") and subprocess.run(["git", "rev-parse"], capture_output=True).returncode == 0:
            assert len(str(a["git_commit"]).split("+")[0]) == 40


def test_dimension_scales_tie_fields_to_time_and_grid(demo_run):
    with h5py.File(demo_run / "run.h5", "r") as f:
        for name in ("piv/u", "maps/exx", "truth/u"):
            ds = f[name]
            assert ds.dims[0][0].name == "/frames/time_s"
            assert ds.dims[1][0].name == "/piv/y" and ds.dims[2][0].name == "/piv/x"
        assert f["metrics/q_abs"].dims[0][0].name == "/frames/time_s"
        assert f["maps/gel_mask"].dims[0][0].name == "/frames/time_s"
        assert f["frames/image"].dims[0][0].name == "/frames/image_time_s"
        np.testing.assert_array_equal(f["piv/u"].dims[2][0][()], f["piv/x"][()])


def test_frames_are_gzip_with_shuffle_and_open_live_reads_a_finished_run(demo_run):
    with open_live(demo_run / "run.h5") as f:
        img = f["frames/image"]
        assert img.compression == "gzip" and img.shuffle and img.chunks == (1, 256, 320)
        assert img.shape[0] == N_FRAMES and f["frames/index"].shape == (N_FRAMES - 1,)


@pytest.mark.skipif(shutil.which("h5dump") is None or shutil.which("h5ls") is None,
                    reason=f"h5dump/h5ls not installed (apt-get install -y {HDF5_TOOLS})")  # fmt: skip
def test_hdf5_tools_read_every_dataset(demo_run):
    path = str(demo_run / "run.h5")
    ls = subprocess.run(["h5ls", "-r", path], capture_output=True, text=True, timeout=60)
    assert ls.returncode == 0 and "ERROR" not in ls.stdout + ls.stderr, ls.stdout + ls.stderr
    with h5py.File(path, "r") as f:
        names = sorted(_datasets(f))
    for name in names:
        assert f"/{name} " in ls.stdout, f"h5ls -r does not list /{name}"
    dump = subprocess.run(["h5dump", "-o", "/dev/null", path], capture_output=True, text=True, timeout=120)
    assert dump.returncode == 0 and "error" not in dump.stderr.lower(), dump.stderr[-2000:]
    one = subprocess.run(["h5dump", "-d", "/metrics/q_abs", "-A", path], capture_output=True, text=True, timeout=60)
    assert one.returncode == 0 and 'ATTRIBUTE "units"' in one.stdout


def test_recording_is_compact_and_its_series_equal_the_archive(demo_run):
    from rerun.chunk import RrdReader

    from gelstream.stream.sinks.readback import read_h5, read_rrd

    reader = RrdReader(str(demo_run / "run.rrd"))
    chunks = list(reader.stream())
    assert len(chunks) <= 60, len(chunks)  # + the blueprint's ~40: the whole file stays under 100
    h5, rrd = read_h5(demo_run / "run.h5"), read_rrd(demo_run / "run.rrd")
    index = h5["frames"]["index"]
    for name in ("hencky_areal_cum", "q_abs", "cos2theta", "valid_fraction", "gel_area_um2"):
        series = rrd["scalars"][f"/metrics/{name}"]
        np.testing.assert_allclose([series[int(i)] for i in index], h5["metrics"][name], rtol=1e-6, equal_nan=True)
    assert rrd["rows"]["/camera/image/gel_outline"] == N_FRAMES - 1
