"""The dense dye texture of the renderer: it moves with the truth's piecewise-affine map."""

import cv2
import numpy as np
import pytest

from gelstream.errors import ConfigError
from gelstream.sim.network import build_network
from gelstream.sim.render import CameraParams, Renderer, true_displacement
from gelstream.sim.truth import ReferenceMap


def _dyed(size=8, shape=(128, 128), **camera):
    net = build_network(size, seed=0)
    r = Renderer(net, shape=shape, camera=CameraParams(**camera), seed=2)
    nodes = np.flatnonzero(~net.is_phantom)
    rmap = ReferenceMap(r.to_px(net.positions[nodes]), max_edge_px=1.5 * r.scale)
    n = r.fill_dye(nodes[rmap.tri.simplices[rmap.material]], net.positions)
    return net, r, nodes, rmap, n


def test_dye_fills_the_material_at_its_density_and_leaves_the_filaments_as_they_were():
    net, r, _nodes, rmap, n = _dyed(dye_per_px2=0.3)
    expected = 0.3 * rmap.area0
    assert abs(n - expected) < 5 * np.sqrt(expected)
    # every dye point lies inside the material (a triangle of the truth's map)
    ref = r.dye_px(net.positions)
    assert np.all(rmap.material[rmap.tri.find_simplex(ref)])
    # without dye the frame is today's frame, noise included
    plain = Renderer(net, shape=(128, 128), seed=2)
    undyed = Renderer(net, shape=(128, 128), camera=CameraParams(dye_per_px2=0.3), seed=2)
    np.testing.assert_array_equal(plain.render(net.positions), undyed.render(net.positions))
    # with dye: the filaments plus the dye's electrons, nothing else
    extra = r.expected_electrons(net.positions) - plain.expected_electrons(net.positions)
    inside = (slice(8, 120), slice(8, 120))
    assert extra[inside].sum() == pytest.approx(r.dye_weight.sum(), rel=0.01)


def test_dye_points_follow_the_truth_map_exactly_on_a_non_affine_motion():
    net, r, nodes, rmap, _ = _dyed(dye_per_px2=0.2)
    rng = np.random.default_rng(5)
    moved = net.positions + rng.normal(0, 0.08, net.positions.shape)
    got = r.dye_px(moved)
    want = rmap.apply(r.to_px(moved[nodes]), r.dye_px(net.positions))
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_dye_image_moves_with_the_true_displacement_to_subpixel_on_an_affine_motion():
    # dye only (no filaments, no puncta): the texture itself must carry the deformation
    net, r, _nodes, _rmap, _ = _dyed(dye_per_px2=0.3, line_e_per_px=0.0, punctum_e=0.0)
    x0 = net.positions
    c = x0.mean(0)
    a = np.array([[0.975, 0.015], [-0.01, 1.02]])
    b = np.array([0.04, -0.03])
    x1 = c + (x0 - c) @ a.T + b
    img0 = r.expected_electrons(x0)
    img1 = r.expected_electrons(x1)
    warp = np.eye(2, 3, dtype=np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-7)
    _, warp = cv2.findTransformECC(img0, img1, warp, cv2.MOTION_AFFINE, criteria, None, 3)
    gx, gy, u, v = true_displacement(x0, x1, r, step_px=8)
    xx, yy = np.meshgrid(gx, gy)
    inside = np.isfinite(u)
    assert inside.mean() > 0.4
    est_u = warp[0, 0] * xx + warp[0, 1] * yy + warp[0, 2] - xx
    est_v = warp[1, 0] * xx + warp[1, 1] * yy + warp[1, 2] - yy
    err = np.hypot(est_u - u, est_v - v)[inside]
    assert np.abs(u[inside]).max() > 1.0  # a motion of a pixel or more
    assert err.max() < 0.05
    # the measured map's areal strain is the truth's 0.5 ln det A
    assert 0.5 * np.log(np.linalg.det(warp[:, :2])) == pytest.approx(0.5 * np.log(np.linalg.det(a)), abs=2e-4)


def test_fill_dye_refuses_bad_input():
    net = build_network(6, seed=0)
    r = Renderer(net, shape=(64, 64), seed=0)
    with pytest.raises(ConfigError, match="dye_per_px2"):
        r.fill_dye(np.array([[0, 1, 2]]), net.positions)
    r2 = Renderer(net, shape=(64, 64), camera=CameraParams(dye_per_px2=0.1), seed=0)
    with pytest.raises(ConfigError, match="triangles"):
        r2.fill_dye(np.array([0, 1, 2]), net.positions)


def test_lattice_source_with_dye_renders_the_truth_map():
    from gelstream.acquisition.lattice import LatticeSource
    from gelstream.stream.scene import scene_from_dict

    src_cfg = {"kind": "lattice", "scene": "pinned", "size": 6, "duration_s": 4.0, "frames_every_s": 2.0,
               "render_px": 64}
    plain = LatticeSource(scene_from_dict({"source": src_cfg}))
    dyed = LatticeSource(scene_from_dict({"source": {**src_cfg, "dye_per_px2": 0.2}}))
    assert plain.renderer.dye_weight.size == 0 and dyed.renderer.dye_weight.size > 100
    a, b = list(plain), list(dyed)
    plain.close()
    dyed.close()
    assert len(a) == len(b) == 3
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa.truth["hencky_window_cum"], fb.truth["hencky_window_cum"])
        assert fb.image.astype(float).sum() > fa.image.astype(float).sum()
