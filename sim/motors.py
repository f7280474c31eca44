"""Myosin motors as rest-length decrements.

Each motor event picks an edge uniformly at random and shortens its rest
length by ``delta`` (clamped at ``rest_min``; a clamped event is counted). The
number of active motors decays as N_m(t) = fraction * N_crosslinkers *
exp(-t / tau_d), and each pulls at rate k_on, so events form a Poisson
process of rate lambda(t) = k_on N_m(t). Its cumulative intensity
Lambda(t) = k_on N_m0 tau_d (1 - exp(-t / tau_d)) is inverted to draw the event
times exactly; the schedule is drawn once, from its own seed, so every
integrator sees the same events.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gelstream.errors import bad_value


@dataclass(frozen=True)
class MotorParams:
    """Motor constants (paper table: delta 0.0185, k_on 0.024, tau_d 1000, fraction 0.1)."""

    delta: float = 0.0185
    k_on: float = 0.024
    tau_d: float = 1000.0
    fraction: float = 0.1
    rest_min: float = 0.2

    def __post_init__(self) -> None:
        for name in ("delta", "k_on", "fraction", "rest_min"):
            v = getattr(self, name)
            if not v >= 0:
                raise bad_value(name, v, "give a value >= 0")
        if not self.tau_d > 0:
            raise bad_value("tau_d", self.tau_d, "give a decay time > 0 (inf: no decay)")


@dataclass(frozen=True)
class MotorSchedule:
    """Event times (sorted) and the edge each event shortens."""

    times: np.ndarray
    edges: np.ndarray

    def between(self, t0: float, t1: float) -> tuple[int, int]:
        """Index range [i0, i1) of the events with t0 <= time < t1."""
        return int(np.searchsorted(self.times, t0, "left")), int(np.searchsorted(self.times, t1, "left"))


def expected_events(n_crosslinkers: int, t: float, motors: MotorParams) -> float:
    """Lambda(t), the expected number of motor events in [0, t]."""
    n0 = motors.fraction * n_crosslinkers
    if np.isinf(motors.tau_d):
        return motors.k_on * n0 * t
    return motors.k_on * n0 * motors.tau_d * -np.expm1(-t / motors.tau_d)


def draw_schedule(
    n_crosslinkers: int, n_edges: int, t_end: float, motors: MotorParams, *, seed, grid: float = 0.5
) -> MotorSchedule:
    """Draw every motor event in [0, t_end) by inverting the cumulative intensity.

    Event times are rounded up to the next multiple of ``grid`` (time units;
    0.5 = 60 ms of experiment, far below a frame interval). The model is the
    gridded process: every integrator applies the same events at the same
    times, and implicit steps of grid/m land on them exactly. ``grid=0``
    keeps the continuous times.
    """
    rng = np.random.default_rng(seed)
    total = expected_events(n_crosslinkers, t_end, motors)
    n = int(rng.poisson(total)) if total > 0 else 0
    lam = np.sort(rng.random(n) * total)
    n0 = motors.fraction * n_crosslinkers
    if np.isinf(motors.tau_d):
        times = lam / (motors.k_on * n0)
    else:
        times = -motors.tau_d * np.log1p(-lam / (motors.k_on * n0 * motors.tau_d))
    if grid > 0:
        times = np.ceil(times / grid - 1e-9) * grid
    edges = rng.integers(0, n_edges, size=n) if n_edges > 0 else np.zeros(0, dtype=np.int64)
    keep = times < t_end
    return MotorSchedule(times=times[keep], edges=edges[keep].astype(np.int64))


def apply_events(rest: np.ndarray, edges: np.ndarray, motors: MotorParams) -> int:
    """Shorten ``rest`` in place for each event edge; returns how many hit the clamp."""
    np.subtract.at(rest, edges, motors.delta)
    low = rest < motors.rest_min
    rest[low] = motors.rest_min
    return int(np.count_nonzero(low))
