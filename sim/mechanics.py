"""Energies, forces and Hessian of the network: the plain-numpy reference.

Stretch, per edge of length r and rest length r0 (s = r - r0)::

    U_s = k_s (s**2 / 2 + alpha * s**4)

Bend, per hinge (i, j, k) with a = x_j - x_i, b = x_k - x_j and the signed
angle phi = atan2(a x b, a . b) (0 when straight; atan2 has no NaN past +-1
and a finite gradient at straight, unlike arccos)::

    U_b = k_b / 2 * phi**2

The paper's overdamped equation divides stretch forces by gamma_par and bend
forces by gamma_perp::

    dx/dt = -grad U_s / gamma_par - grad U_b / gamma_perp = -grad V,
    V = U_s / gamma_par + U_b / gamma_perp

so it is a gradient flow of V (not of U_s + U_b): V never increases while the
rest lengths and the pinned set are fixed, and the Jacobian -hess V is
symmetric. The physical force F = -grad(U_s + U_b) decides depinning.

Degenerate geometry: an edge shorter than `R_EPS` has no direction; it keeps
its energy, gets zero force and the isotropic stiffness U_s''(r) I. A hinge
with an arm shorter than `R_EPS` has no angle; it contributes nothing. All
outputs stay finite.

`sim.kernels` holds the fast (numba) versions; these are their references.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

R_EPS = 1e-9


@dataclass(frozen=True)
class MechanicsParams:
    """Mechanical constants in the paper's units (l0 = 1, eta = 1, k_bend = 1)."""

    k_stretch: float = 800.0
    alpha: float = 0.025
    k_bend: float = 1.0
    gamma_par: float = 1.69
    gamma_perp: float = 2.64


def stretch_energy(x: np.ndarray, edges: np.ndarray, rest: np.ndarray, p: MechanicsParams) -> float:
    """Total stretch energy U_s."""
    d = x[edges[:, 1]] - x[edges[:, 0]]
    s = np.hypot(d[:, 0], d[:, 1]) - rest
    return float(np.sum(p.k_stretch * (0.5 * s**2 + p.alpha * s**4)))


def stretch_forces(x: np.ndarray, edges: np.ndarray, rest: np.ndarray, p: MechanicsParams) -> np.ndarray:
    """-grad U_s, shape (n_nodes, 2)."""
    d = x[edges[:, 1]] - x[edges[:, 0]]
    r = np.hypot(d[:, 0], d[:, 1])
    s = r - rest
    du = p.k_stretch * (s + 4.0 * p.alpha * s**3)
    ok = r > R_EPS
    n = np.zeros_like(d)
    n[ok] = d[ok] / r[ok, None]
    fb = -du[:, None] * n
    f = np.zeros_like(x)
    np.add.at(f, edges[:, 1], fb)
    np.add.at(f, edges[:, 0], -fb)
    return f


def _hinge_geometry(x: np.ndarray, hinges: np.ndarray):
    a = x[hinges[:, 1]] - x[hinges[:, 0]]
    b = x[hinges[:, 2]] - x[hinges[:, 1]]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    dot = np.sum(a * b, axis=1)
    phi = np.arctan2(cross, dot)
    a2 = np.sum(a * a, axis=1)
    b2 = np.sum(b * b, axis=1)
    ok = (a2 > R_EPS**2) & (b2 > R_EPS**2)
    return a, b, phi, a2, b2, ok


def bend_energy(x: np.ndarray, hinges: np.ndarray, p: MechanicsParams) -> float:
    """Total bend energy U_b."""
    if hinges.shape[0] == 0:
        return 0.0
    _, _, phi, _, _, ok = _hinge_geometry(x, hinges)
    return float(np.sum(0.5 * p.k_bend * phi[ok] ** 2))


def bend_forces(x: np.ndarray, hinges: np.ndarray, p: MechanicsParams) -> np.ndarray:
    """-grad U_b, shape (n_nodes, 2)."""
    f = np.zeros_like(x)
    if hinges.shape[0] == 0:
        return f
    a, b, phi, a2, b2, ok = _hinge_geometry(x, hinges)
    a2 = np.where(ok, a2, 1.0)
    b2 = np.where(ok, b2, 1.0)
    dphi_da = np.column_stack([a[:, 1], -a[:, 0]]) / a2[:, None]
    dphi_db = np.column_stack([-b[:, 1], b[:, 0]]) / b2[:, None]
    c = np.where(ok, -p.k_bend * phi, 0.0)[:, None]
    np.add.at(f, hinges[:, 0], -c * dphi_da)
    np.add.at(f, hinges[:, 1], c * (dphi_da - dphi_db))
    np.add.at(f, hinges[:, 2], c * dphi_db)
    return f


def velocity(x: np.ndarray, edges: np.ndarray, rest: np.ndarray, hinges: np.ndarray, p: MechanicsParams) -> np.ndarray:
    """The paper's right-hand side F_s / gamma_par + F_b / gamma_perp (= -grad V)."""
    return stretch_forces(x, edges, rest, p) / p.gamma_par + bend_forces(x, hinges, p) / p.gamma_perp


def potential(x: np.ndarray, edges: np.ndarray, rest: np.ndarray, hinges: np.ndarray, p: MechanicsParams) -> float:
    """V = U_s / gamma_par + U_b / gamma_perp, the functional the dynamics descends."""
    return stretch_energy(x, edges, rest, p) / p.gamma_par + bend_energy(x, hinges, p) / p.gamma_perp


def _theta_hessian(v: np.ndarray) -> np.ndarray:
    """Hessian of atan2(v_y, v_x) w.r.t. v, shape (m, 2, 2)."""
    vx, vy = v[:, 0], v[:, 1]
    r4 = (vx**2 + vy**2) ** 2
    h = np.empty((v.shape[0], 2, 2))
    h[:, 0, 0] = 2 * vx * vy / r4
    h[:, 0, 1] = h[:, 1, 0] = (vy**2 - vx**2) / r4
    h[:, 1, 1] = -2 * vx * vy / r4
    return h


def hessian_dense(
    x: np.ndarray, edges: np.ndarray, rest: np.ndarray, hinges: np.ndarray, p: MechanicsParams
) -> np.ndarray:
    """Dense Hessian of V, shape (2 n_nodes, 2 n_nodes), dof order (x0, y0, x1, y1, ...).

    For small systems and tests only.
    """
    n = x.shape[0]
    h = np.zeros((2 * n, 2 * n))
    d = x[edges[:, 1]] - x[edges[:, 0]]
    r = np.hypot(d[:, 0], d[:, 1])
    s = r - rest
    du = p.k_stretch * (s + 4 * p.alpha * s**3)
    d2u = p.k_stretch * (1 + 12 * p.alpha * s**2)
    for e, (ia, ib) in enumerate(edges):
        if r[e] > R_EPS:
            nv = d[e] / r[e]
            k = d2u[e] * np.outer(nv, nv) + du[e] / r[e] * (np.eye(2) - np.outer(nv, nv))
        else:
            k = d2u[e] * np.eye(2)
        k = k / p.gamma_par
        for pa, pb, sign in ((ia, ia, 1), (ia, ib, -1), (ib, ia, -1), (ib, ib, 1)):
            h[2 * pa : 2 * pa + 2, 2 * pb : 2 * pb + 2] += sign * k
    if hinges.shape[0]:
        a, b, phi, a2, b2, ok = _hinge_geometry(x, hinges)
        ha = _theta_hessian(np.where(ok[:, None], a, 1.0))
        hb = _theta_hessian(np.where(ok[:, None], b, 1.0))
        ca, cb = (-1.0, 1.0, 0.0), (0.0, -1.0, 1.0)
        for m, nodes in enumerate(hinges):
            if not ok[m]:
                continue
            ga = np.array([a[m, 1], -a[m, 0]]) / a2[m]
            gb = np.array([-b[m, 1], b[m, 0]]) / b2[m]
            g = [-ga, ga - gb, gb]
            for P in range(3):
                for Q in range(3):
                    blk = np.outer(g[P], g[Q]) + phi[m] * (ca[P] * ca[Q] * -ha[m] + cb[P] * cb[Q] * hb[m])
                    i, j = nodes[P], nodes[Q]
                    h[2 * i : 2 * i + 2, 2 * j : 2 * j + 2] += p.k_bend * blk / p.gamma_perp
    return h
