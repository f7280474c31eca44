"""Window-scale and area truth of the lattice (`sim.truth`) against analytic maps."""

import numpy as np
import pytest

from gelstream.sim.truth import ReferenceMap, outline_wall_gaps_px, wall_gap_px, window_hencky


def _grid_nodes(n=41, span=200.0):
    g = np.linspace(0.0, span, n)
    xx, yy = np.meshgrid(g, g)
    return np.column_stack([xx.ravel(), yy.ravel()])


def test_affine_map_gives_half_log_det_everywhere_and_the_area_ratio():
    ref = _grid_nodes()
    a = np.array([[0.9, 0.05], [-0.02, 0.8]])
    cur = ref @ a.T + np.array([3.0, -2.0])
    rmap = ReferenceMap(ref, max_edge_px=8.0)
    x = y = np.arange(30.0, 171.0, 16.0)
    h = window_hencky(rmap, cur, x, y, 32.0)
    np.testing.assert_allclose(h, 0.5 * np.log(np.linalg.det(a)), atol=1e-9)
    assert rmap.material_area(cur) / rmap.area0 == pytest.approx(np.linalg.det(a), rel=1e-12)
    # a window reaching outside the network is NaN, not extrapolated
    assert np.isnan(window_hencky(rmap, cur, np.array([5.0]), np.array([100.0]), 32.0)).all()


def test_window_average_of_a_sinusoidal_map_is_log_of_the_mean_not_the_mean_of_logs():
    ref = _grid_nodes(n=121)
    eps, k = 0.4, 2 * np.pi / 40.0
    cur = ref.copy()
    cur[:, 0] = ref[:, 0] + eps / k * np.sin(k * ref[:, 0])  # F_xx = 1 + eps cos(kx)
    rmap = ReferenceMap(ref, max_edge_px=3.0)
    c, w = np.array([60.0, 75.0, 100.0]), 32.0
    h = window_hencky(rmap, cur, c, np.array([100.0]), w)[0]
    fxx = 1 + eps / k * (np.sin(k * (c + w / 2)) - np.sin(k * (c - w / 2))) / w  # exact window mean
    np.testing.assert_allclose(h, 0.5 * np.log(fxx), atol=1e-3)  # nodes every 1.7 px: linear interpolation
    # the mean of the local 0.5 ln J over the same window differs (Jensen): the scale matters
    xs = np.linspace(c[0] - w / 2, c[0] + w / 2, 4001)
    local = np.mean(0.5 * np.log(1 + eps * np.cos(k * xs)))
    assert local < h[0] - 0.01


def test_material_area_leaves_out_long_boundary_triangles():
    # an L-shaped set of nodes: the hull's bay is not material
    ref = np.array([(i, j) for i in range(11) for j in range(11) if i <= 4 or j <= 4], float) * 10.0
    rmap = ReferenceMap(ref, max_edge_px=15.0)
    # the L is 6400 px^2; its hull 8200; only the re-entrant corner's short triangle (50 px^2) may join
    assert 6400 <= rmap.area0 <= 6450


def test_outline_area_is_the_affine_area_and_leaves_out_torn_strands():
    # a 21 x 11 node grid, 4 px apart: its outline is exactly its 80 x 40 px rectangle
    xs, ys = np.meshgrid(np.arange(21) * 4.0 + 10, np.arange(11) * 4.0 + 10)
    ref = np.column_stack([xs.ravel(), ys.ravel()])
    rm = ReferenceMap(ref, max_edge_px=6.0)
    shape = (80, 120)
    assert rm.outline_area(ref, shape) == pytest.approx(80 * 40, rel=0.01)
    # uniform contraction by 0.8 about the centre: area x 0.64
    c = ref.mean(0)
    assert rm.outline_area(c + 0.8 * (ref - c), shape) == pytest.approx(0.64 * 80 * 40, rel=0.02)
    # the right column stays at its wall while the rest contracts to the left by 40 %: the cells next to it are
    # stretched > 3x and torn; the outline is the contracted block only, the material area counts the gap
    cur = ref.copy()
    body = ref[:, 0] < ref[:, 0].max()
    cur[body, 0] = 10 + 0.6 * (ref[body, 0] - 10)
    block = (cur[body, 0].max() - 10) * 40
    assert rm.outline_area(cur, shape) == pytest.approx(block, rel=0.03)
    assert rm.material_area(cur) > 1.1 * rm.outline_area(cur, shape)


def test_wall_gap_is_the_median_distance_across_the_wall_and_ignores_sliding_along_it():
    left = np.column_stack([np.zeros(5), np.arange(5) * 10.0])
    right = np.column_stack([np.full(5, 100.0), np.arange(5) * 10.0])
    ref = np.vstack([left, right, [[50.0, 20.0]]])
    walls = [np.arange(5), np.arange(5, 10)]
    cur = ref.copy()
    cur[:5, 1] += 20.0  # the left wall's nodes slide along the wall: not off it
    cur[5:10, 0] -= [0.0, 0.0, 7.0, 8.0, 9.0]  # three of the right wall's five nodes leave it
    cur[10] = [0.0, 0.0]  # an interior node counts for nothing
    assert wall_gap_px(ref, cur, walls) == pytest.approx(7.0)
    cur[7, 0] = 100.0  # two of five off: the median node is still at the wall
    assert wall_gap_px(ref, cur, walls) == pytest.approx(0.0)
    assert wall_gap_px(ref, cur, []) == 0.0


def test_outline_wall_gaps_are_the_median_rows_distance_from_each_wall():
    up = 4
    raster = np.zeros((64 * up, 64 * up), bool)
    raster[10 * up:50 * up, 5 * up:45 * up] = True  # material from x = 5 to 45 px on 40 rows
    assert outline_wall_gaps_px(raster, (2.0, 50.0), upsample=up) == pytest.approx((3.0, 5.0))
    raster[10 * up:35 * up, 5 * up:13 * up] = False  # 25 of 40 rows peel 8 px off the left wall: the median row
    assert outline_wall_gaps_px(raster, (2.0, 50.0), upsample=up) == pytest.approx((11.0, 5.0))
    raster[10 * up:35 * up, 5 * up:13 * up] = True
    raster[10 * up:25 * up, 5 * up:13 * up] = False  # 15 of 40 rows: the median row still at its place
    assert outline_wall_gaps_px(raster, (2.0, 50.0), upsample=up) == pytest.approx((3.0, 5.0))
    assert np.isnan(outline_wall_gaps_px(np.zeros((8, 8), bool), (0.0, 2.0))[0])
