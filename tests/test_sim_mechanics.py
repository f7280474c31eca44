"""Network construction, energies, forces and Hessian: numba vs numpy vs finite differences."""

import numpy as np
import pytest

from gelstream.sim import kernels
from gelstream.sim import mechanics as M
from gelstream.sim.network import build_network
from gelstream.sim.system import System

P = M.MechanicsParams()


@pytest.fixture(scope="module")
def deformed():
    net = build_network(6, seed=3)
    rng = np.random.default_rng(0)
    x = net.positions + 0.05 * rng.standard_normal(net.positions.shape)
    rest = 1.0 - 0.05 * rng.random(net.n_edges)
    return net, x, rest


def _fd_grad(fun, x, eps=1e-6):
    g = np.zeros(x.size)
    for k in range(x.size):
        xp = x.copy().ravel()
        xm = x.copy().ravel()
        xp[k] += eps
        xm[k] -= eps
        g[k] = (fun(xp.reshape(x.shape)) - fun(xm.reshape(x.shape))) / (2 * eps)
    return g.reshape(x.shape)


def test_network_filaments_are_collinear_unit_runs():
    net = build_network(8, seed=1, prune=False)
    d = net.positions[net.edges[:, 1]] - net.positions[net.edges[:, 0]]
    np.testing.assert_allclose(np.hypot(d[:, 0], d[:, 1]), 1.0, atol=1e-12)
    ang = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 180
    assert set(np.round(ang).astype(int)) <= {0, 60, 120}
    for f in np.unique(net.edge_filament):  # one direction per filament
        assert np.ptp(np.round(ang[net.edge_filament == f])) == 0
    a = net.positions[net.hinges[:, 1]] - net.positions[net.hinges[:, 0]]
    b = net.positions[net.hinges[:, 2]] - net.positions[net.hinges[:, 1]]
    np.testing.assert_allclose(a, b, atol=1e-12)  # hinges straight at rest


def test_network_crosslinkers_and_phantoms():
    net = build_network(10, seed=2, prune=False)
    # a phantom node shares its site with exactly one non-phantom node and sits on one filament
    for n in np.flatnonzero(net.is_phantom):
        same = np.flatnonzero((net.site == net.site[n]).all(1))
        assert same.size == 2 and (~net.is_phantom[same]).sum() == 1
        fils = set(net.edge_filament[(net.edges == n).any(1)])
        assert len(fils) == 1
    # every node carries at most two filaments
    for n in range(net.n_nodes):
        assert len(set(net.edge_filament[(net.edges == n).any(1)])) <= 2
    assert net.n_crosslinkers > 0 and net.is_phantom.any()


def test_network_seeded_and_pruned():
    a = build_network(10, p_occ=0.6, seed=5)
    b = build_network(10, p_occ=0.6, seed=5)
    np.testing.assert_array_equal(a.edges, b.edges)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(a.n_edges), (a.edges[:, 0], a.edges[:, 1])), shape=(a.n_nodes,) * 2)
    assert connected_components(g, directed=False)[0] == 1
    raw = build_network(10, p_occ=0.6, seed=5, prune=False)
    assert raw.n_nodes >= a.n_nodes


def test_forces_are_minus_gradient(deformed):
    net, x, rest = deformed
    fs = M.stretch_forces(x, net.edges, rest, P)
    np.testing.assert_allclose(fs, -_fd_grad(lambda y: M.stretch_energy(y, net.edges, rest, P), x), atol=1e-5)
    fb = M.bend_forces(x, net.hinges, P)
    np.testing.assert_allclose(fb, -_fd_grad(lambda y: M.bend_energy(y, net.hinges, P), x), atol=1e-6)
    v = M.velocity(x, net.edges, rest, net.hinges, P)
    np.testing.assert_allclose(v, -_fd_grad(lambda y: M.potential(y, net.edges, rest, net.hinges, P), x), atol=1e-5)


def test_hessian_matches_fd_of_velocity(deformed):
    net, x, rest = deformed
    h = M.hessian_dense(x, net.edges, rest, net.hinges, P)
    cols = []
    for k in range(x.size):
        xp = x.copy().ravel()
        xm = x.copy().ravel()
        xp[k] += 1e-6
        xm[k] -= 1e-6
        vp = M.velocity(xp.reshape(x.shape), net.edges, rest, net.hinges, P)
        vm = M.velocity(xm.reshape(x.shape), net.edges, rest, net.hinges, P)
        cols.append(-(vp - vm).ravel() / 2e-6)
    np.testing.assert_allclose(h, np.array(cols).T, atol=1e-4 * np.abs(h).max())
    np.testing.assert_allclose(h, h.T, atol=1e-9)


def test_numba_kernels_match_numpy(deformed):
    net, x, rest = deformed
    s = System(net, rest=rest.copy())
    v, f = np.empty_like(x), np.empty_like(x)
    kernels.velocity_and_force(
        x, s.edges, rest, s.hinges, P.k_stretch, P.alpha, P.k_bend, P.gamma_par, P.gamma_perp, v, f
    )
    np.testing.assert_allclose(v, M.velocity(x, net.edges, rest, net.hinges, P), atol=1e-10)
    np.testing.assert_allclose(f, M.stretch_forces(x, net.edges, rest, P) + M.bend_forces(x, net.hinges, P), atol=1e-10)
    us, ub = s.energies(x)
    assert us == pytest.approx(M.stretch_energy(x, net.edges, rest, P), rel=1e-12)
    assert ub == pytest.approx(M.bend_energy(x, net.hinges, P), rel=1e-12)
    np.testing.assert_allclose(s.hessian(x).toarray(), M.hessian_dense(x, net.edges, rest, net.hinges, P), atol=1e-9)


def test_signed_angle_is_smooth_at_straight():
    x = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    hinges = np.array([[0, 1, 2]])
    assert M.bend_energy(x, hinges, P) == 0.0
    np.testing.assert_array_equal(M.bend_forces(x, hinges, P), 0.0)
    h = M.hessian_dense(x, np.zeros((0, 2), int), np.zeros(0), hinges, P)
    assert np.all(np.isfinite(h)) and np.abs(h).max() > 0  # finite bending stiffness at straight
    # a kink by +-0.1 rad has the same energy either way, forces of opposite sign
    for sgn in (1, -1):
        y = x.copy()
        y[2] = [1 + np.cos(0.1), sgn * np.sin(0.1)]
        assert M.bend_energy(y, hinges, P) == pytest.approx(0.5 * 0.01)


def test_zero_length_edge_is_finite():
    x = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    edges = np.array([[0, 1], [1, 2]])
    rest = np.ones(2)
    hinges = np.array([[0, 1, 2]])
    net_like = dict(edges=edges, rest=rest, hinges=hinges)
    us = M.stretch_energy(x, edges, rest, P)
    assert us == pytest.approx(P.k_stretch * (0.5 + P.alpha))  # the collapsed edge keeps its energy
    f = M.stretch_forces(x, edges, rest, P)
    np.testing.assert_array_equal(f[0], 0.0)  # no direction: no force from the collapsed edge
    h = M.hessian_dense(x, **net_like, p=P)
    assert np.all(np.isfinite(h))
    v, ff = np.empty_like(x), np.empty_like(x)
    kernels.velocity_and_force(x, edges, rest, hinges, P.k_stretch, P.alpha, P.k_bend, P.gamma_par, P.gamma_perp, v, ff)
    assert np.all(np.isfinite(v)) and np.all(np.isfinite(ff))
    us_k, ub_k = kernels.energies(x, edges, rest, hinges, P.k_stretch, P.alpha, P.k_bend)
    assert us_k == pytest.approx(us) and ub_k == 0.0
