"""Explicit Euler: the reference (oracle) integrator.

x_{n+1} = x_n + dt v(x_n). Stable only for dt < 2 / lambda_max(hess V)
(about 7.9e-4 at the paper's stiffnesses). Above the limit the stiffest mode
flips sign every step and grows, then the anharmonic springs bound it into an
oscillation that never turns into NaN; two checks catch it: an a-priori
estimate of lambda_max (``check_stability=True``, sparse eigensolver on the
free-dof Hessian) and a run-time detector in the kernel (the step reverses
without shrinking for ``patience`` consecutive steps).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse.linalg as spla

from gelstream.sim import kernels
from gelstream.sim.integrators.base import IntegrationError, Integrator
from gelstream.sim.system import System


def explicit_stability_limit(system: System, x: np.ndarray) -> float:
    """2 / lambda_max of the free-dof Hessian of V at x: the explicit Euler step limit."""
    free = system.free_dofs()
    h = system.hessian(x)[free][:, free]
    lam = spla.eigsh(h, k=1, which="LA", return_eigenvectors=False, tol=1e-4, maxiter=5000)[0]
    return float(2.0 / lam) if lam > 0 else float("inf")


class ExplicitEuler(Integrator):
    """Forward Euler on a fixed step, walls released after every step (numba loop).

    Parameters
    ----------
    system : System
    dt : float
        Step (time units); must be below `explicit_stability_limit`.
    check_stability : bool
        Estimate the limit before the first step and raise if dt exceeds it.
    patience : int
        Consecutive non-decaying sign reversals that mark the run as unstable.
    """

    name = "explicit_euler"
    order = 1
    implicit = False

    def __init__(self, system: System, *, dt: float, check_stability: bool = True, patience: int = 50) -> None:
        super().__init__(system, dt=dt)
        self.check_stability = check_stability
        self.patience = int(patience)
        self._checked = False

    def advance(self, x0: np.ndarray, t0: float, t1: float) -> np.ndarray:
        s = self.system
        x = np.array(x0, dtype=np.float64, copy=True)
        if self.check_stability and not self._checked:
            limit = explicit_stability_limit(s, x)
            self._checked = True
            if self.dt >= limit:
                raise IntegrationError(
                    f"explicit_euler: dt={self.dt:g} is above the stability limit {limit:.3g} "
                    "(2/lambda_max): use a smaller dt or an implicit integrator"
                )
        if s.y_fixed.any():
            raise IntegrationError(
                "explicit_euler: held y coordinates (walls.mirror_rows) are not supported: use an implicit integrator"
            )
        span = t1 - t0
        n_full = int(np.floor(span / self.dt * (1 + 1e-12)))
        rest_dt = span - n_full * self.dt
        m = s.mech
        args = (
            s.edges,
            s.rest,
            s.hinges,
            m.k_stretch,
            m.alpha,
            m.k_bend,
            m.gamma_par,
            m.gamma_perp,
            s.pinned,
            s.walls.f_depin_h,
            s.walls.f_depin_v,
        )
        done, released, unstable = kernels.explicit_euler_steps(
            x, *args, float(t0), self.dt, n_full, s.depin_time, self.patience
        )
        s.n_released_total += released
        self.stats["steps"] += done
        self.stats["rhs_evals"] += done
        if unstable:
            raise IntegrationError(
                f"explicit_euler: dt={self.dt:g} is unstable: the step reversed without decaying for "
                f"{self.patience} steps near t={t0 + done * self.dt:.6g} (above 2/lambda_max): use a smaller dt"
            )
        if rest_dt > 1e-12 * max(1.0, abs(t1)):
            _, rel, _ = kernels.explicit_euler_steps(
                x, *args, float(t0 + n_full * self.dt), rest_dt, 1, s.depin_time, self.patience
            )
            s.n_released_total += rel
            self.stats["steps"] += 1
            self.stats["rhs_evals"] += 1
        s.release_walls(x, t1)
        self._check_finite(x, t1)
        return x
