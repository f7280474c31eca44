"""Integrators behind one interface, chosen by name like `scipy.integrate.solve_ivp` methods.

>>> integ = make_integrator("backward_euler", system, dt=0.5)
>>> x = integ.advance(x, t0, t1)

See `base` for the contract every method keeps.
"""

from __future__ import annotations

from gelstream.errors import bad_value
from gelstream.sim.integrators.base import IntegrationError, Integrator
from gelstream.sim.integrators.explicit import ExplicitEuler, explicit_stability_limit
from gelstream.sim.integrators.implicit import BDF2, BackwardEuler

INTEGRATORS: dict[str, type[Integrator]] = {c.name: c for c in (ExplicitEuler, BackwardEuler, BDF2)}


def make_integrator(method: str | type[Integrator], system, *, dt: float, **options) -> Integrator:
    """Build an integrator from a registry name or an `Integrator` subclass."""
    if isinstance(method, str):
        if method not in INTEGRATORS:
            raise bad_value("integrator", method, f"choose one of {sorted(INTEGRATORS)}")
        cls = INTEGRATORS[method]
    elif isinstance(method, type) and issubclass(method, Integrator):
        cls = method
    else:
        raise bad_value("integrator", method, f"give a name in {sorted(INTEGRATORS)} or an Integrator subclass")
    return cls(system, dt=dt, **options)


__all__ = [
    "BDF2",
    "INTEGRATORS",
    "BackwardEuler",
    "ExplicitEuler",
    "IntegrationError",
    "Integrator",
    "explicit_stability_limit",
    "make_integrator",
]
