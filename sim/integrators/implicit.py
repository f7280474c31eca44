"""Implicit integrators: backward Euler and BDF2, sparse Newton with a reused factorisation.

Each step solves, on the free dofs, ``y - b - c v(y) = 0`` (backward Euler:
``b = x_n``, ``c = h``; BDF2: the two-step combination) by a simplified
(chord) Newton iteration: the matrix ``A = I + c hess V`` on the fixed sparse
pattern is factorised once with SuperLU and reused across iterations and
steps while the iteration contracts fast enough. It is refactorised at the
current iterate when the contraction rate exceeds ``slow_rate``, when the
step coefficient ``c`` changes, and after any wall lets go (the free set
changed). A singular factorisation (compressive buckling can make A
indefinite and singular) or a Newton failure with a fresh factorisation
halves the step, down to ``dt_min``. The initial guess is a linear
extrapolation of the last step (``predictor=True``).

``lu_single`` (default True) factorises ``A`` in
single precision: the chord iteration needs only an approximate inverse (its
residual stays float64), so the iterates and the converged steps are those of
the float64 factors to ~1e-8 lattice units (tested), for ~20 % less factorising
and solving.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from gelstream.errors import bad_value
from gelstream.sim.integrators.base import IntegrationError, Integrator
from gelstream.sim.system import System


class _Implicit(Integrator):
    """Shared Newton machinery; subclasses define `_step_coefficients`."""

    implicit = True

    def __init__(
        self,
        system: System,
        *,
        dt: float,
        newton_tol: float = 2e-5,
        max_iter: int = 20,
        slow_rate: float = 1.5,
        max_refactor: int = 2,
        anderson: int = 3,
        predict_across_events: bool = True,
        lu_single: bool = True,
        dt_min: float = 1e-6,
        predictor: bool = True,
        dt_max: float | None = None,
        lte_tol: float = 2e-6,
    ) -> None:
        super().__init__(system, dt=dt)
        self.dt_max = float(dt if dt_max is None else dt_max)
        if not self.dt_max >= self.dt:
            raise bad_value("dt_max", dt_max, f"give a largest step >= dt={dt}")
        self.lte_tol = float(lte_tol)
        self._h_next = self.dt
        if not newton_tol > 0:
            raise bad_value("newton_tol", newton_tol, "give a tolerance > 0 (lattice units)")
        if not dt_min > 0:
            raise bad_value("dt_min", dt_min, "give a smallest step > 0")
        self.newton_tol = float(newton_tol)
        self.max_iter = int(max_iter)
        self.slow_rate = float(slow_rate)
        self.max_refactor = int(max_refactor)
        self.anderson = int(anderson)
        self.predict_across_events = bool(predict_across_events)
        self.lu_single = bool(lu_single)
        self._x_last = None  # last accepted step, for the predictor of backward Euler
        self._h_last = None
        self.dt_min = float(dt_min)
        self.predictor = bool(predictor)
        self.stats.update(factorisations=0, solves=0, halvings=0, newton_failures=0, singular=0)
        self._lu = None
        self._lu_c = None
        self._sub = None
        self._lu_cache: dict = {}
        self._rest_seen = None
        self._free = None
        self._released_seen = -1
        self._x_prev = None  # previous accepted state (history) and its step
        self._h_prev = None

    # -- linear algebra -------------------------------------------------
    def _refresh_free(self) -> None:
        if self._released_seen != self.system.n_released_total or self._free is None:
            self._free = self.system.free_dofs()
            self._released_seen = self.system.n_released_total
            self._lu = None
            self._lu_cache.clear()
            self._sub = None
            self._x_prev = None  # the trajectory has a kink where a node let go

    def _factorise(self, y: np.ndarray, c: float) -> bool:
        if self._sub is None:
            # map the free-dof submatrix of the fixed pattern once per free set
            h = self.system.hessian(y)
            probe = sp.csr_matrix((np.arange(1, h.nnz + 1, dtype=np.float64), h.indices, h.indptr), shape=h.shape)
            sub = probe[self._free][:, self._free].tocsr()
            sub.sort_indices()
            self._sub = (sub.data.astype(np.int64) - 1, sub.indices, sub.indptr, sub.shape)
            rows = np.repeat(np.arange(sub.shape[0]), np.diff(sub.indptr))
            self._diag_pos = np.flatnonzero(rows == sub.indices)
        h = self.system.hessian(y)
        take, indices, indptr, shape = self._sub
        data = c * h.data[take]
        data[self._diag_pos] += 1.0
        if self.lu_single:
            # the chord iteration only needs an approximate inverse (its residual is float64): single-precision
            # factors are ~25 % cheaper to build and to apply and change no converged step beyond newton_tol
            data = data.astype(np.float32)
        # A = I + c hess V is symmetric, so its CSR arrays are also its CSC arrays
        a = sp.csc_matrix((data, indices, indptr), shape=shape)
        self.stats["factorisations"] += 1
        try:
            self._lu = splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        except RuntimeError:  # "Factor is exactly singular"
            self.stats["singular"] += 1
            self._lu = None
            return False
        self._lu_c = c
        if len(self._lu_cache) >= 2:  # BDF2 alternates two step coefficients
            self._lu_cache.pop(next(iter(self._lu_cache)))
        self._lu_cache[round(c, 12)] = self._lu
        return True

    def _newton(self, b: np.ndarray, c: float, y: np.ndarray) -> np.ndarray | None:
        """Solve y - b - c v(y) = 0 on the free dofs from guess y; None on failure.

        Converged when the estimated distance to the solution, rho / (1 - rho)
        times the last correction (rho: the observed contraction rate of the
        corrections), is below ``newton_tol`` lattice units (Hairer & Wanner's
        criterion), or when the first correction is already below
        ``newton_tol / 10``.

        The chord iteration (the factorisation of an earlier iterate or
        step) is accelerated by Anderson mixing over the last ``anderson``
        corrections: a stale factorisation after motor events contracts at
        0.5-0.9 per iteration on its own, and the mixing restores fast
        convergence without refactorising. The factorisation is redone at the
        current iterate (at most ``max_refactor`` times per solve) when the
        corrections grow by more than ``slow_rate``; the solve fails (the step
        is halved) only when they still grow by more than 2x with a fresh one.
        A single large correction between small ones (one node snapping
        through in the max norm) is therefore no longer a failure.
        """
        s = self.system
        free = self._free
        if free.size == 0:
            return b.copy()
        fresh = False
        if self._lu is None or abs(self._lu_c - c) > 1e-9 * c:
            cached = self._lu_cache.get(round(c, 12))
            if cached is not None:
                self._lu, self._lu_c = cached, c
            elif not self._factorise(y, c):
                return None
            else:
                fresh = True
        y = y.copy()
        yf = y.reshape(-1)
        bfree = b.reshape(-1)[free]
        yfree = yf[free]
        prev = None
        refactored = 0
        m = self.anderson
        # Anderson: the last m differences of the corrections and of the iterates, rows of a ring buffer
        # (the least-squares fit does not depend on their order)
        d_f = np.empty((m, free.size)) if m else None
        d_y = np.empty((m, free.size)) if m else None
        n_hist = 0
        f_last = y_last = None
        for _ in range(self.max_iter):
            v = s.rhs(y)
            self.stats["rhs_evals"] += 1
            g = yfree - bfree - c * v.reshape(-1)[free]
            delta = self._lu.solve(g.astype(np.float32) if self.lu_single else g).astype(np.float64)
            self.stats["solves"] += 1
            norm = float(np.max(np.abs(delta)))
            if not np.isfinite(norm):
                return None
            if prev is not None:
                rho = norm / prev
                slow = rho > self.slow_rate
                if slow and refactored < self.max_refactor:
                    # a stale (or far) factorisation: refactorise here and redo this correction
                    if not self._factorise(y, c):
                        return None
                    refactored += 1
                    fresh = True
                    prev = None
                    n_hist = 0
                    f_last = None
                    continue
                if fresh and rho > 2.0:
                    return None  # diverging even with a fresh Jacobian (buckling): halve the step
            if m:
                step = -delta
                if f_last is not None:
                    row = n_hist % m
                    np.subtract(step, f_last, out=d_f[row])
                    np.subtract(yfree, y_last, out=d_y[row])
                    n_hist += 1
                f_last, y_last = step, yfree
                k = min(n_hist, m)
                if k:
                    df = d_f[:k]
                    gram = df @ df.T
                    gram.flat[:: k + 1] += 1e-12 * float(np.trace(gram)) + 1e-300
                    gamma = np.linalg.solve(gram, df @ step)
                    step = step - gamma @ d_y[:k] - gamma @ df
                yfree = yfree + step
            else:
                yfree = yfree - delta
            yf[free] = yfree
            if prev is None:
                if norm < 0.1 * self.newton_tol:
                    return y
            else:
                rho = norm / prev
                if rho < 1.0 and rho / (1.0 - rho) * norm < self.newton_tol:
                    return y
            prev = norm
        return None

    # -- stepping -------------------------------------------------------
    def _step_coefficients(self, x: np.ndarray, h: float):
        """(b, c, guess) of the nonlinear equation y - b - c v(y) = 0 for a step h from x."""
        raise NotImplementedError

    def advance(self, x0: np.ndarray, t0: float, t1: float) -> np.ndarray:
        s = self.system
        x = np.array(x0, dtype=np.float64, copy=True)
        t = float(t0)
        if self._rest_seen is None or not np.array_equal(self._rest_seen, s.rest):
            # motor events since the last call: the trajectory has a kink, drop the history
            self._rest_seen = s.rest.copy()
            self._x_prev = None
            if not self.predict_across_events:
                self._x_last = None
            self._h_next = self.dt
        h_try = self._h_next
        while t1 - t > 1e-12 * max(1.0, abs(t1)):
            self._refresh_free()
            h = min(h_try, t1 - t)
            b, c, guess = self._step_coefficients(x, h)
            y = self._newton(b, c, guess)
            if y is None:
                self.stats["newton_failures"] += 1
                self._lu = None
                self._lu_cache.clear()
                self._x_prev = None
                h_try = h / 2
                self.stats["halvings"] += 1
                if h_try < self.dt_min:
                    raise IntegrationError(
                        f"{self.name}: Newton failed and the step was halved below dt_min={self.dt_min:g} "
                        f"at t={t:.6g}: the network may be singular (check for loose pieces; prune=True)"
                    )
                continue
            had_history = self._x_prev is not None and self.predictor
            self._x_prev, self._h_prev = x, h
            self._x_last, self._h_last = x, h
            x = y
            t = t + h if t1 - (t + h) > 1e-12 * max(1.0, abs(t1)) else t1
            self.stats["steps"] += 1
            if s.release_walls(x, t):
                h_try = self.dt
            elif h_try < self.dt:  # recovering from a halving
                h_try = min(self.dt, 2 * h_try)
            elif had_history and self.dt_max > self.dt:
                # Milne-type estimate: the linear predictor and the corrector differ by ~2 LTE
                lte = 0.5 * float(np.max(np.abs(y - guess)))
                if lte < 0.25 * self.lte_tol and h >= h_try * (1 - 1e-9):
                    h_try = min(self.dt_max, 2 * h_try)
                elif lte > self.lte_tol:
                    h_try = max(self.dt, 0.5 * h_try)
        self._h_next = h_try
        self._check_finite(x, t1)
        return x


class BackwardEuler(_Implicit):
    """Backward (implicit) Euler, first order, L-stable: y = x + h v(y)."""

    name = "backward_euler"
    order = 1

    def _step_coefficients(self, x, h):
        guess = x
        if self.predictor and self._x_last is not None:
            guess = x + (h / self._h_last) * (x - self._x_last)
            self.system.hold(guess, x)
        return x, h, guess


class BDF2(_Implicit):
    """Variable-step BDF2, second order (first step, and after a release, backward Euler).

    With w = h_n / h_{n-1}: y - (1+w)^2/(1+2w) x_n + w^2/(1+2w) x_{n-1} = h (1+w)/(1+2w) v(y).
    """

    name = "bdf2"
    order = 2

    def _step_coefficients(self, x, h):
        if self._x_prev is None:
            return x, h, x
        w = h / self._h_prev
        b = ((1 + w) ** 2 * x - w**2 * self._x_prev) / (1 + 2 * w)
        c = h * (1 + w) / (1 + 2 * w)
        guess = x + w * (x - self._x_prev) if self.predictor else x
        self.system.hold(guess, x)
        return b, c, guess
