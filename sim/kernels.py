"""The numba kernels of the simulator (the only module in `sim` that imports numba).

Each kernel has a plain-numpy reference it is tested against:
`velocity_and_force` and `energies` -> `sim.mechanics`; `hessian_values` ->
`sim.mechanics.hessian_dense`; `explicit_euler_steps` -> a Python loop over
`sim.mechanics.velocity`; `splat_segments` and `splat_points` -> `sim.render.splat_segments_reference`.
Every kernel is compiled with ``cache=True`` (compiled once per machine) and
``nogil=True`` (the simulated camera runs the integrator in a thread).
"""

from __future__ import annotations

import numpy as np
from numba import njit

R_EPS = 1e-9  # same as sim.mechanics.R_EPS


@njit(cache=True, nogil=True)
def velocity_and_force(x, edges, rest, hinges, k_s, alpha, k_b, g_par, g_perp, v_out, f_out):
    """v = F_s/gamma_par + F_b/gamma_perp and F = F_s + F_b, written into v_out, f_out (n, 2)."""
    v_out[:] = 0.0
    f_out[:] = 0.0
    for e in range(edges.shape[0]):
        a = edges[e, 0]
        b = edges[e, 1]
        dx = x[b, 0] - x[a, 0]
        dy = x[b, 1] - x[a, 1]
        r = np.sqrt(dx * dx + dy * dy)
        if r <= R_EPS:
            continue
        s = r - rest[e]
        c = -k_s * (s + 4.0 * alpha * s * s * s) / r
        fx = c * dx
        fy = c * dy
        f_out[b, 0] += fx
        f_out[b, 1] += fy
        f_out[a, 0] -= fx
        f_out[a, 1] -= fy
        v_out[b, 0] += fx / g_par
        v_out[b, 1] += fy / g_par
        v_out[a, 0] -= fx / g_par
        v_out[a, 1] -= fy / g_par
    for m in range(hinges.shape[0]):
        i = hinges[m, 0]
        j = hinges[m, 1]
        k = hinges[m, 2]
        ax = x[j, 0] - x[i, 0]
        ay = x[j, 1] - x[i, 1]
        bx = x[k, 0] - x[j, 0]
        by = x[k, 1] - x[j, 1]
        a2 = ax * ax + ay * ay
        b2 = bx * bx + by * by
        if a2 <= R_EPS * R_EPS or b2 <= R_EPS * R_EPS:
            continue
        phi = np.arctan2(ax * by - ay * bx, ax * bx + ay * by)
        c = -k_b * phi
        gax = ay / a2
        gay = -ax / a2
        gbx = -by / b2
        gby = bx / b2
        fix = -c * gax
        fiy = -c * gay
        fjx = c * (gax - gbx)
        fjy = c * (gay - gby)
        fkx = c * gbx
        fky = c * gby
        f_out[i, 0] += fix
        f_out[i, 1] += fiy
        f_out[j, 0] += fjx
        f_out[j, 1] += fjy
        f_out[k, 0] += fkx
        f_out[k, 1] += fky
        v_out[i, 0] += fix / g_perp
        v_out[i, 1] += fiy / g_perp
        v_out[j, 0] += fjx / g_perp
        v_out[j, 1] += fjy / g_perp
        v_out[k, 0] += fkx / g_perp
        v_out[k, 1] += fky / g_perp


@njit(cache=True, nogil=True)
def energies(x, edges, rest, hinges, k_s, alpha, k_b):
    """(U_stretch, U_bend)."""
    us = 0.0
    for e in range(edges.shape[0]):
        a = edges[e, 0]
        b = edges[e, 1]
        dx = x[b, 0] - x[a, 0]
        dy = x[b, 1] - x[a, 1]
        s = np.sqrt(dx * dx + dy * dy) - rest[e]
        s2 = s * s
        us += k_s * (0.5 * s2 + alpha * s2 * s2)
    ub = 0.0
    for m in range(hinges.shape[0]):
        i = hinges[m, 0]
        j = hinges[m, 1]
        k = hinges[m, 2]
        ax = x[j, 0] - x[i, 0]
        ay = x[j, 1] - x[i, 1]
        bx = x[k, 0] - x[j, 0]
        by = x[k, 1] - x[j, 1]
        if ax * ax + ay * ay <= R_EPS * R_EPS or bx * bx + by * by <= R_EPS * R_EPS:
            continue
        phi = np.arctan2(ax * by - ay * bx, ax * bx + ay * by)
        ub += 0.5 * k_b * phi * phi
    return us, ub


@njit(cache=True, nogil=True)
def _theta_hess(vx, vy):
    r2 = vx * vx + vy * vy
    r4 = r2 * r2
    return 2.0 * vx * vy / r4, (vy * vy - vx * vx) / r4, -2.0 * vx * vy / r4


@njit(cache=True, nogil=True)
def hessian_values(x, edges, rest, hinges, k_s, alpha, k_b, g_par, g_perp, slot, data):
    """Accumulate the Hessian of V into CSR ``data`` through the fixed pattern ``slot``.

    Entry order (what ``slot`` maps to a CSR position): edge e, block
    (aa, ab, ba, bb), row r, col c at ``16 e + 4 blk + 2 r + c``; then hinge m,
    node block (P, Q) of (i, j, k) at ``16 n_edges + 36 m + 4 (3 P + Q) + 2 r + c``.
    """
    data[:] = 0.0
    ne = edges.shape[0]
    for e in range(ne):
        a = edges[e, 0]
        b = edges[e, 1]
        dx = x[b, 0] - x[a, 0]
        dy = x[b, 1] - x[a, 1]
        r = np.sqrt(dx * dx + dy * dy)
        s = r - rest[e]
        d2u = k_s * (1.0 + 12.0 * alpha * s * s) / g_par
        if r > R_EPS:
            du = k_s * (s + 4.0 * alpha * s * s * s) / g_par
            nx = dx / r
            ny = dy / r
            t = du / r
            kxx = d2u * nx * nx + t * (1.0 - nx * nx)
            kxy = (d2u - t) * nx * ny
            kyy = d2u * ny * ny + t * (1.0 - ny * ny)
        else:
            kxx = d2u
            kxy = 0.0
            kyy = d2u
        base = 16 * e
        for blk in range(4):
            sign = 1.0 if (blk == 0 or blk == 3) else -1.0
            o = base + 4 * blk
            data[slot[o]] += sign * kxx
            data[slot[o + 1]] += sign * kxy
            data[slot[o + 2]] += sign * kxy
            data[slot[o + 3]] += sign * kyy
    g = np.empty((3, 2))
    ca = np.array([-1.0, 1.0, 0.0])
    cb = np.array([0.0, -1.0, 1.0])
    for m in range(hinges.shape[0]):
        i = hinges[m, 0]
        j = hinges[m, 1]
        k = hinges[m, 2]
        ax = x[j, 0] - x[i, 0]
        ay = x[j, 1] - x[i, 1]
        bx = x[k, 0] - x[j, 0]
        by = x[k, 1] - x[j, 1]
        a2 = ax * ax + ay * ay
        b2 = bx * bx + by * by
        if a2 <= R_EPS * R_EPS or b2 <= R_EPS * R_EPS:
            continue
        phi = np.arctan2(ax * by - ay * bx, ax * bx + ay * by)
        gax = ay / a2
        gay = -ax / a2
        gbx = -by / b2
        gby = bx / b2
        g[0, 0] = -gax
        g[0, 1] = -gay
        g[1, 0] = gax - gbx
        g[1, 1] = gay - gby
        g[2, 0] = gbx
        g[2, 1] = gby
        haxx, haxy, hayy = _theta_hess(ax, ay)
        hbxx, hbxy, hbyy = _theta_hess(bx, by)
        kb = k_b / g_perp
        base = 16 * ne + 36 * m
        for P in range(3):
            for Q in range(3):
                wa = -ca[P] * ca[Q] * phi
                wb = cb[P] * cb[Q] * phi
                o = base + 4 * (3 * P + Q)
                data[slot[o]] += kb * (g[P, 0] * g[Q, 0] + wa * haxx + wb * hbxx)
                data[slot[o + 1]] += kb * (g[P, 0] * g[Q, 1] + wa * haxy + wb * hbxy)
                data[slot[o + 2]] += kb * (g[P, 1] * g[Q, 0] + wa * haxy + wb * hbxy)
                data[slot[o + 3]] += kb * (g[P, 1] * g[Q, 1] + wa * hayy + wb * hbyy)


@njit(cache=True, nogil=True)
def release_exceeding(f, pinned, f_h, f_v, t, depin_time):
    """Release pinned nodes whose force exceeds a threshold (|F_x| > f_h or |F_y| > f_v).

    A force exactly at the threshold holds. Sets ``depin_time`` of each
    released node to ``t``; returns how many were released.
    """
    n = 0
    for i in range(pinned.shape[0]):
        if pinned[i] and (abs(f[i, 0]) > f_h or abs(f[i, 1]) > f_v):
            pinned[i] = False
            depin_time[i] = t
            n += 1
    return n


@njit(cache=True, nogil=True)
def explicit_euler_steps(
    x, edges, rest, hinges, k_s, alpha, k_b, g_par, g_perp, pinned, f_h, f_v, t0, dt, n_steps, depin_time, patience
):
    """Take ``n_steps`` explicit Euler steps in place, releasing walls after every step.

    Returns ``(steps_done, released, unstable)``. ``unstable`` is set (and the
    loop stops) when for ``patience`` consecutive steps the step reversed
    direction (v_n . v_{n-1} < 0) without shrinking (|v_n| >= |v_{n-1}|): the
    signature of dt above 2 / lambda_max, where the stiffest mode flips sign
    each step and grows into a bounded oscillation instead of NaN.
    """
    n = x.shape[0]
    v = np.empty((n, 2))
    f = np.empty((n, 2))
    vprev = np.zeros((n, 2))
    released = 0
    bad = 0
    have_prev = False
    for step in range(n_steps):
        velocity_and_force(x, edges, rest, hinges, k_s, alpha, k_b, g_par, g_perp, v, f)
        released += release_exceeding(f, pinned, f_h, f_v, t0 + step * dt, depin_time)
        dot = 0.0
        nv = 0.0
        npv = 0.0
        for i in range(n):
            if pinned[i]:
                v[i, 0] = 0.0
                v[i, 1] = 0.0
            dot += v[i, 0] * vprev[i, 0] + v[i, 1] * vprev[i, 1]
            nv += v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1]
            npv += vprev[i, 0] * vprev[i, 0] + vprev[i, 1] * vprev[i, 1]
        if have_prev and dot < 0.0 and nv >= npv and nv > 0.0:
            bad += 1
            if bad >= patience:
                return step, released, True
        else:
            bad = 0
        for i in range(n):
            x[i, 0] += dt * v[i, 0]
            x[i, 1] += dt * v[i, 1]
            vprev[i, 0] = v[i, 0]
            vprev[i, 1] = v[i, 1]
        have_prev = True
    return n_steps, released, False


@njit(cache=True, nogil=True)
def splat_segments(p0, p1, weight, img, step_px):
    """Bilinearly splat straight segments p0 -> p1 (px, (x, y)) into ``img`` (rows, cols).

    Each segment deposits ``weight * length`` spread over samples ``step_px``
    apart, so brightness per unit length is the same at any zoom.
    """
    h = img.shape[0]
    w = img.shape[1]
    for s in range(p0.shape[0]):
        x0 = p0[s, 0]
        y0 = p0[s, 1]
        dx = p1[s, 0] - x0
        dy = p1[s, 1] - y0
        length = np.sqrt(dx * dx + dy * dy)
        if not (length == length) or not (weight[s] == weight[s]):  # NaN-safe: skip
            continue
        ns = int(length / step_px) + 1
        q = weight[s] * length / ns
        for t in range(ns):
            u = (t + 0.5) / ns
            px = x0 + u * dx
            py = y0 + u * dy
            ix = int(np.floor(px))
            iy = int(np.floor(py))
            fx = px - ix
            fy = py - iy
            if ix >= 0 and iy >= 0 and ix < w and iy < h:
                img[iy, ix] += q * (1 - fx) * (1 - fy)
            if ix + 1 >= 0 and iy >= 0 and ix + 1 < w and iy < h:
                img[iy, ix + 1] += q * fx * (1 - fy)
            if ix >= 0 and iy + 1 >= 0 and ix < w and iy + 1 < h:
                img[iy + 1, ix] += q * (1 - fx) * fy
            if ix + 1 >= 0 and iy + 1 >= 0 and ix + 1 < w and iy + 1 < h:
                img[iy + 1, ix + 1] += q * fx * fy


@njit(cache=True, nogil=True)
def splat_points(pts, weight, img):
    """Bilinearly splat points (px, (x, y)) of the given weights into ``img`` (NaN points skipped)."""
    h = img.shape[0]
    w = img.shape[1]
    for s in range(pts.shape[0]):
        px = pts[s, 0]
        py = pts[s, 1]
        if not (px == px and py == py):
            continue
        ix = int(np.floor(px))
        iy = int(np.floor(py))
        fx = px - ix
        fy = py - iy
        q = weight[s]
        if ix >= 0 and iy >= 0 and ix < w and iy < h:
            img[iy, ix] += q * (1 - fx) * (1 - fy)
        if ix + 1 >= 0 and iy >= 0 and ix + 1 < w and iy < h:
            img[iy, ix + 1] += q * fx * (1 - fy)
        if ix >= 0 and iy + 1 >= 0 and ix < w and iy + 1 < h:
            img[iy + 1, ix] += q * (1 - fx) * fy
        if ix + 1 >= 0 and iy + 1 >= 0 and ix + 1 < w and iy + 1 < h:
            img[iy + 1, ix + 1] += q * fx * fy
