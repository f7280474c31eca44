"""Renderer (kernel vs reference, truth fields), the simulated-camera source and `gelstream sim`."""

import h5py
import numpy as np
import pytest

from gelstream.cli import main
from gelstream.sim import kernels
from gelstream.sim.network import build_network
from gelstream.sim.render import Renderer, mean_areal_hencky, splat_segments_reference, true_displacement


def test_splat_kernel_matches_reference_and_conserves_mass():
    rng = np.random.default_rng(0)
    p0 = rng.uniform(2, 30, (20, 2))
    p1 = rng.uniform(2, 30, (20, 2))
    w = rng.uniform(0.5, 2, 20)
    img = np.zeros((32, 32))
    kernels.splat_segments(p0, p1, w, img, 0.7)
    ref = splat_segments_reference(p0, p1, w, (32, 32), 0.7)
    np.testing.assert_allclose(img, ref, atol=1e-12)
    assert img.sum() == pytest.approx(np.sum(w * np.hypot(*(p1 - p0).T)))
    pts = np.array([[3.25, 4.5], [np.nan, 1.0]])
    im2 = np.zeros((8, 8))
    kernels.splat_points(pts, np.array([2.0, 5.0]), im2)
    assert im2.sum() == pytest.approx(2.0) and im2[4, 3] == pytest.approx(2 * 0.75 * 0.5)


def test_render_is_uint16_and_brighter_on_filaments():
    net = build_network(8, seed=0)
    r = Renderer(net, shape=(96, 128), seed=1)
    img = r.render(net.positions)
    assert img.dtype == np.uint16 and img.shape == (96, 128)
    lam = r.expected_electrons(net.positions)
    on = lam > np.percentile(lam, 90)
    assert img[on].mean() > img[~on].mean() + 20
    # noise has the camera's variance: signal + read noise^2
    resid = img.astype(float) - (lam + r.camera.offset_adu)
    assert np.var(resid / np.sqrt(lam + r.camera.read_noise_e**2)) == pytest.approx(1.0, rel=0.05)
    assert r.last_saturated == 0


def test_true_displacement_and_hencky_of_affine_motions():
    net = build_network(8, seed=0)
    r = Renderer(net, shape=(128, 128), seed=0)
    x = net.positions
    _gx, _gy, u, v = true_displacement(x, x + np.array([0.1, -0.05]), r, step_px=8)
    inside = np.isfinite(u)
    assert inside.mean() > 0.4
    np.testing.assert_allclose(u[inside], 0.1 * r.scale, rtol=1e-5)
    np.testing.assert_allclose(v[inside], -0.05 * r.scale, rtol=1e-5)
    c = x.mean(0)
    scaled = c + 0.9 * (x - c)
    assert mean_areal_hencky(x, scaled) == pytest.approx(np.log(0.9), rel=1e-9)  # 0.5 ln(0.81)


def test_lattice_source_yields_frames_with_truth():
    from gelstream.acquisition.base import FrameSource
    from gelstream.acquisition.lattice import LatticeSource
    from gelstream.stream.scene import scene_from_dict

    sc = scene_from_dict(
        {
            "source": {
                "kind": "lattice",
                "scene": "pinned",
                "size": 6,
                "duration_s": 6.0,
                "frames_every_s": 2.0,
                "render_px": 64,
            }
        }
    )
    src = LatticeSource(sc)
    assert isinstance(src, FrameSource)
    frames = list(src)
    src.close()
    assert len(frames) == src.n_frames == 4
    assert [f.time_s for f in frames] == pytest.approx([0, 2, 4, 6])
    for f in frames:
        assert f.image.shape == src.shape and f.image.dtype == np.uint16
        assert f.truth["u_px"].shape == (f.truth["truth_y_px"].size, f.truth["truth_x_px"].size)
        assert np.isfinite(f.truth["energy"]) and f.truth["detached"] is False
    assert frames[-1].truth["energy"] > 0  # motors loaded the pinned network
    assert src.truth_meta["wall_columns_px"][0] < src.truth_meta["wall_columns_px"][1]
    # nothing tears in 6 s: the outline and the material area change alike, from 0 at the first frame
    assert frames[0].truth["outline_hencky_cum"] == 0.0
    out, mat = frames[-1].truth["outline_hencky_cum"], frames[-1].truth["area_hencky_cum"]
    assert np.isfinite(out) and abs(out - mat) < 0.01


def test_cli_sim_writes_h5_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "run"
    args = [
        "sim",
        "ci-pinned-detach",
        "--out",
        str(out),
        "--render-px",
        "32",
        "--no-progress",
        "--duration-s",
        "12",
        "--frames-every-s",
        "3",
    ]
    assert main(args) == 0
    with h5py.File(out / "sim.h5") as f:
        n = f["sim/time_s"].shape[0]
        assert n == 5 and f["sim/positions"].shape[0] == n and f["frames/image"].shape == (n, 32, 32)
        assert f["sim/energy_stretch"].shape == (n,) and f["sim/energy_bend"].shape == (n,)
        dt = f["truth/depin_time_s"][:]
        assert np.all((dt >= 0) & (dt <= 12.0))
        assert dt.size == f["truth/depin_node"].shape[0]
    assert main(args) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["sim", "ci-free", "--out", str(out), "--frames-every-s", "0"]) == 2


def test_lattice_source_frame_count_when_the_duration_is_not_a_multiple():
    from gelstream.acquisition.lattice import LatticeSource
    from gelstream.stream.scene import scene_from_dict

    sc = scene_from_dict(
        {
            "source": {
                "kind": "lattice",
                "scene": "free",
                "size": 5,
                "duration_s": 5.0,
                "frames_every_s": 2.0,
                "render_px": 32,
            }
        }
    )
    src = LatticeSource(sc)
    frames = list(src)
    src.close()
    assert len(frames) == src.n_frames == 4
    assert [f.time_s for f in frames] == pytest.approx([0, 2, 4, 5])


def test_lattice_source_pinned_detach_reports_the_detachment():
    from gelstream.acquisition.lattice import LatticeSource
    from gelstream.stream.scene import scene_from_dict

    sc = scene_from_dict(
        {
            "source": {
                "kind": "lattice",
                "scene": "pinned-detach",
                "size": 8,
                "duration_s": 240.0,
                "frames_every_s": 20.0,
                "render_px": 64,
                "seed": 2,
            }
        }
    )
    src = LatticeSource(sc)
    frames = list(src)
    src.close()
    td = src.truth_meta["detach_time_s"]
    assert td is not None and 0 < td <= 240.0
    flags = [f.truth["detached"] for f in frames]
    assert flags == sorted(flags)  # once detached, stays detached
    for f in frames:
        assert f.truth["detached"] == (f.time_s >= td)
    depin = src.truth_meta["depin_time_s"]
    assert depin == sorted(depin) and min(depin) <= td
    assert frames[-1].truth["released_fraction"] >= 0.5 * min(len(w) for w in src._walls) / sum(
        len(w) for w in src._walls
    )
    # the visible detachment: the first frame whose wall gap (median wall node off its wall) reaches 6 px
    gaps = [f.truth["wall_gap_px"] for f in frames]
    assert gaps[0] == 0.0 and all(g >= 0 for g in gaps)
    edge = src.truth_meta["detach_frame_edge"]
    first = next((f.index for f, g in zip(frames, gaps, strict=True) if g >= 6.0), None)
    assert edge == first
    rows = [f.truth["wall_gap_outline_px"] for f in frames]  # the same on the outline's median row
    assert rows[0] == 0.0 and all(g >= 0 for g in rows)
    assert src.truth_meta["detach_frame_outline"] == next(
        (f.index for f, g in zip(frames, rows, strict=True) if g >= 6.0), None)


def test_lattice_source_slow_consumer_gets_every_frame_and_close_stops_the_thread():
    import time

    from gelstream.acquisition.lattice import LatticeSource
    from gelstream.stream.scene import scene_from_dict

    sc = scene_from_dict(
        {
            "source": {
                "kind": "lattice",
                "scene": "free",
                "size": 5,
                "duration_s": 9.0,
                "frames_every_s": 1.0,
                "render_px": 32,
            }
        }
    )
    src = LatticeSource(sc)
    got = []
    for f in src:  # the producer fills the queue (4) long before we read: it must still end cleanly
        got.append(f.index)
        time.sleep(0.15)
    src.close()
    assert got == list(range(src.n_frames))
    src2 = LatticeSource(sc)
    it = iter(src2)
    next(it)
    src2.close()
    assert not src2._thread.is_alive()


def test_lattice_source_config_offers_every_sim_scene_and_names_the_choices():
    from gelstream.errors import ConfigError
    from gelstream.sim.scenes import SCENES
    from gelstream.stream.scene import scene_from_dict

    for name in SCENES:
        assert scene_from_dict({"source": {"kind": "lattice", "scene": name}}).source.scene == name
    with pytest.raises(ConfigError, match=r"source\.scene='pinned-stuck'.*pinned-long"):
        scene_from_dict({"source": {"kind": "lattice", "scene": "pinned-stuck"}})
