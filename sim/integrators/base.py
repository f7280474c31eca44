"""The integrator contract and the registry.

Contract (every method in the registry keeps it)
------------------------------------------------
An integrator is built as ``cls(system, *, dt, **options)`` for one `System`
and then only ever asked ``x1 = integrator.advance(x0, t0, t1)``:

- ``x0`` (n_nodes, 2) float64 is not modified; a new array is returned.
- Between calls the driver may change ``system.rest`` (motor events) and
  nothing else; inside ``[t0, t1]`` rest lengths are constant.
- Pinned nodes (``system.pinned``) do not move.
- After every internal step, at that step's end time ``t``, the integrator
  calls ``system.release_walls(x, t)``; when it returns > 0 the pinned set has
  shrunk and the method must take that into account before the next step
  (implicit methods refactorise).
- It lands exactly on ``t1`` (the last step is shortened) and takes steps no
  longer than ``dt`` (adaptive methods: ``dt_max``, and they return to ``dt``
  after any motor event or release). The driver that wants a fixed step grid calls ``advance``
  with ``t1 - t0 == dt`` (motor events are then applied on the step grid).
- It raises `IntegrationError` when it cannot go on (explicit Euler above its
  stability limit; implicit methods whose step halving reached ``dt_min``),
  never returns NaN silently.
- ``stats`` (dict of int) counts ``steps``, ``rhs_evals`` and, for implicit
  methods, ``factorisations``, ``solves``, ``halvings``.

Class attributes: ``name`` (registry key), ``order`` (global order of
accuracy in dt, checked by the tests), ``implicit`` (bool).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from gelstream.errors import GelstreamError, bad_value
from gelstream.sim.system import System


class IntegrationError(GelstreamError):
    """An integrator could not advance (unstable step, Newton failure at the smallest step)."""


class Integrator:
    """Base class: see the module docstring for the contract."""

    name: ClassVar[str] = ""
    order: ClassVar[int] = 1
    implicit: ClassVar[bool] = False

    def __init__(self, system: System, *, dt: float) -> None:
        if not (np.isfinite(dt) and dt > 0):
            raise bad_value("dt", dt, "give a finite step > 0 (time units)")
        self.system = system
        self.dt = float(dt)
        self.stats: dict[str, int] = {"steps": 0, "rhs_evals": 0}

    def advance(self, x0: np.ndarray, t0: float, t1: float) -> np.ndarray:
        """Advance from t0 to t1 under the contract; returns the new positions."""
        raise NotImplementedError

    def _check_finite(self, x: np.ndarray, t: float) -> None:
        if not np.all(np.isfinite(x)):
            raise IntegrationError(f"{self.name}: positions became non-finite at t={t:.6g}: reduce dt={self.dt}")
