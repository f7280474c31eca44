"""The time loop: motor events on a step grid, integrator between them, snapshots.

Motor events are applied at their scheduled times (drawn on the event grid of
`sim.motors.draw_schedule`), then the walls are checked, then the integrator
advances to the next event or snapshot time (it lands on it exactly). The
schedule is drawn once from its own seed, so every integrator sees the same
events at the same times and the comparison measures integration error only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value
from gelstream.sim import motors as motors_mod
from gelstream.sim.integrators import Integrator, make_integrator
from gelstream.sim.system import System


@dataclass(frozen=True)
class Snapshot:
    """The state at one recorded time."""

    t: float
    x: np.ndarray
    energy_stretch: float
    energy_bend: float
    n_pinned: int
    n_events: int
    n_clamped: int


def simulate(
    system: System,
    x0: np.ndarray,
    schedule: motors_mod.MotorSchedule,
    *,
    t_end: float,
    record_every: float,
    integrator: str | type[Integrator] | Integrator = "backward_euler",
    dt: float = 0.5,
    motors: motors_mod.MotorParams | None = None,
    on_snapshot: Callable[[Snapshot], None] | None = None,
    **integrator_options,
) -> Iterator[Snapshot]:
    """Run from t = 0 to t_end, yielding a `Snapshot` at 0 and every ``record_every``.

    Parameters
    ----------
    system : System
        Modified in place (rest lengths, pinned set, depin times).
    x0 : ndarray (n_nodes, 2)
    schedule : MotorSchedule
        Motor events (times, edges); those at or after t_end are ignored.
    t_end, record_every : float
        Time units; snapshots at multiples of record_every and at t_end.
    integrator : str, Integrator subclass or instance
    dt : float
        Largest integrator step (ignored when an instance is given).
    motors : MotorParams
        delta and rest_min of the events.
    """
    if not (np.isfinite(t_end) and t_end >= 0):
        raise bad_value("t_end", t_end, "give a finite duration >= 0")
    if not (np.isfinite(record_every) and record_every > 0):
        raise bad_value("record_every", record_every, "give a snapshot interval > 0")
    motors = motors or motors_mod.MotorParams()
    integ = (
        integrator
        if isinstance(integrator, Integrator)
        else make_integrator(integrator, system, dt=dt, **integrator_options)
    )
    t_end = float(t_end)
    keep = schedule.times < t_end
    ev_t, ev_edges = schedule.times[keep], schedule.edges[keep]
    n_rec = int(np.floor(t_end / record_every + 1e-9))
    rec_t = np.unique(np.minimum(np.append(np.arange(1, n_rec + 1) * record_every, t_end), t_end))
    rec_t = rec_t[rec_t > 0] if t_end > 0 else np.array([0.0])
    x = np.array(x0, dtype=np.float64, copy=True)
    n_events = n_clamped = 0
    t = 0.0
    i_ev = 0
    i_rec = 0

    def snap() -> Snapshot:
        us, ub = system.energies(x)
        s = Snapshot(t, x.copy(), us, ub, int(system.pinned.sum()), n_events, n_clamped)
        if on_snapshot is not None:
            on_snapshot(s)
        return s

    system.release_walls(x, t)
    yield snap()
    while t < t_end:
        j = i_ev
        while j < ev_t.size and ev_t[j] <= t:
            j += 1
        if j > i_ev:
            n_clamped += motors_mod.apply_events(system.rest, ev_edges[i_ev:j], motors)
            n_events += j - i_ev
            i_ev = j
            system.release_walls(x, t)
        t_next = min(rec_t[i_rec], ev_t[i_ev] if i_ev < ev_t.size else t_end)
        x = integ.advance(x, t, t_next)
        t = t_next
        if t >= rec_t[i_rec]:
            while i_rec < rec_t.size and rec_t[i_rec] <= t:
                i_rec += 1
            yield snap()
            if i_rec >= rec_t.size:
                break
