"""Named simulation scenes: the paper's table read literally, and the calibrated one.

- ``free``: the table's mechanics and motors, no walls (the control).
- ``pinned``: the same between two walls with the table's thresholds
  (f_depin_h = 148, f_depin_v = 74 per node). It never depins: see below.
- ``pinned-detach`` (calibrated): the table's thresholds kept, the motor
  budget raised to what they assume: N_m0 = DETACH_MOTOR_FRACTION (1.0) x
  N_crosslinkers instead of 0.1, about 10 steps per edge.
- ``free-motors10``: ``free`` with that motor budget (its control).
- ``pinned-weak``: the other reading: the table's motors kept, both
  thresholds x WEAK_SCALE (0.15).
- ``pinned-long``: ``pinned-detach`` with the top and bottom rows held in y
  (mirror planes: a gel that continues along the walls, as in a long
  chamber seen through a smaller field of view); the smallest change that
  makes the area strain wait for the walls (see docs/sim.md).
- ``hourglass``: strong adhesion, the motors of ``pinned-detach`` and the
  thresholds x HOURGLASS_SCALE (10): the walls hold and the gel necks at its
  centre (the paper: necking whose stability grows with the adhesion).
- ``ci-free``, ``ci-pinned``, ``ci-pinned-detach``: the same on an 8 x 8
  lattice over a short span, with motors 20x faster and thresholds scaled
  to match, for tests (seconds).

Why the table never depins. The thresholds are written f = k_s n delta with
n = 10-20 (h) and m = 5 (v): the force of a wall filament each of whose
edges has been shortened n times. But the motor budget of the same table
is far smaller: events arrive at k_on N_m0 e^{-t/tau_d} with
N_m0 = 0.1 N_crosslinkers, so over all time there are
k_on 0.1 N_xl tau_d = 2.4 N_xl events, about one per edge (40 x 40:
~3700 events on ~3650 edges, 99.99 % of them inside 30 min; 24 x 24: 1.07
per edge). A tension of about k_s delta = 15 per accumulated step, shared
over a wall node's filaments, gives wall forces of tens, not hundreds:
on 40 x 40 (seed 1) the largest |F_x| on any wall node is 29 at t = 500,
43 at 2000 and saturates at 45, the largest |F_y| saturates at 51
(thresholds 148 and 74). The distribution over wall nodes is very skewed:
on 24 x 24 (seed 0, `tools/sim_calibrate.py --forces`) the ratio
max(|F_x|/148, |F_y|/74) saturates at 0.17 (median node), 0.35 (90th
percentile) and 0.53 (largest) by t ~ 2000. And a release barely loads the
neighbours (no avalanche): with thresholds x 0.25 the first node goes at
t ~ 300-350 but only 23-25 % ever go.

Two ways to make the table consistent, both measured on 24 x 24 over 5
seeds (docs/sim.md, tools/sim_reproduction.py, tools/sim_calibrate.py):

- pinned-detach: keep the adhesion, give the motors the budget the
  thresholds were derived from (N_m0 = 1.0 N_xl, ~10 steps per edge). The
  first wall nodes go at 26-44 s, half of one wall by 99-162 s, 65-77 %
  in all; contraction reaches 18-35 % (free-motors10: 18-23 %, tau ~ 140 s);
  E_sim builds up to the releases and drops sharply at the large ones.
  Chosen as the calibrated scene: it changes one number, the one the
  thresholds' own formula says is inconsistent, and it detaches inside the
  window with the paper's signatures (rapid contraction and E_sim drops at
  release).
- pinned-weak: keep the motors, weaken the adhesion (the paper notes
  depinning only "where the boundary adhesion strength was weak enough"):
  thresholds x 0.15 (f_h = 22.2, f_v = 11.1). Detaches (half of one wall by
  55-133 s) but contracts only ~1 %, and E_sim barely drops.

A release barely loads its neighbours at the table's budget (no
avalanche): thresholds x 0.25 release 23-25 % of the wall nodes, x 0.35
under 10 %, x 0.6 none (24 x 24, 3 seeds).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from gelstream.errors import bad_value
from gelstream.sim.mechanics import MechanicsParams
from gelstream.sim.motors import MotorParams, draw_schedule
from gelstream.sim.network import build_network
from gelstream.sim.system import System
from gelstream.sim.walls import WallParams

TIME_UNIT_S = 0.12  # one simulation time unit in seconds of experiment (paper table)
WEAK_SCALE = 0.15
DETACH_MOTOR_FRACTION = 1.0
HOURGLASS_SCALE = 10.0


@dataclass(frozen=True)
class SimScene:
    """Everything that defines one simulated experiment.

    Attributes
    ----------
    name : str
    size : int
        Lattice sites per side.
    duration : float
        Simulated span, time units (1 unit = TIME_UNIT_S s).
    dt, dt_max : float
        Integrator step and largest adaptive step, time units.
    """

    name: str
    size: int = 40
    p_occ: float = 0.8
    duration: float = 15000.0
    mech: MechanicsParams = field(default_factory=MechanicsParams)
    motors: MotorParams = field(default_factory=MotorParams)
    walls: WallParams = field(default_factory=WallParams)
    integrator: str = "backward_euler"
    dt: float = 0.25
    dt_max: float = 4.0
    event_grid: float = 0.5
    seed: int = 0

    def build(self) -> tuple[System, np.ndarray, object]:
        """(system, initial positions, motor schedule) for this scene's seed.

        The network, the motor schedule and (elsewhere) the camera noise use
        independent streams spawned from ``seed``.
        """
        ss = np.random.SeedSequence(self.seed)
        s_net, s_mot, _ = ss.spawn(3)
        net = build_network(self.size, p_occ=self.p_occ, seed=np.random.default_rng(s_net))
        sched = draw_schedule(
            net.n_crosslinkers,
            net.n_edges,
            self.duration,
            self.motors,
            seed=np.random.default_rng(s_mot),
            grid=self.event_grid,
        )
        return System(net, mech=self.mech, walls=self.walls), net.positions.copy(), sched

    def integrator_options(self) -> dict:
        return {"dt_max": self.dt_max} if self.integrator != "explicit_euler" else {}


_TABLE_WALLS = WallParams(f_depin_h=148.0, f_depin_v=74.0)
_CI_MOTORS = MotorParams(k_on=0.024 * 20, tau_d=50.0)

SCENES: dict[str, SimScene] = {
    "free": SimScene("free", walls=WallParams(pinned=False)),
    "pinned": SimScene("pinned", walls=_TABLE_WALLS),
    "pinned-detach": SimScene("pinned-detach", motors=MotorParams(fraction=DETACH_MOTOR_FRACTION), walls=_TABLE_WALLS),
    "pinned-weak": SimScene("pinned-weak", walls=WallParams(f_depin_h=148.0 * WEAK_SCALE, f_depin_v=74.0 * WEAK_SCALE)),
    # the other reading: keep the table's adhesion, give the motors the budget its thresholds assume
    "free-motors10": SimScene(
        "free-motors10", motors=MotorParams(fraction=DETACH_MOTOR_FRACTION), walls=WallParams(pinned=False)
    ),
    # strong adhesion: the motors of pinned-detach, thresholds x HOURGLASS_SCALE: the walls hold, the free
    # top and bottom edges are pulled in most far from the walls, the gel necks at its centre
    "hourglass": SimScene(
        "hourglass",
        motors=MotorParams(fraction=DETACH_MOTOR_FRACTION),
        walls=WallParams(f_depin_h=148.0 * HOURGLASS_SCALE, f_depin_v=74.0 * HOURGLASS_SCALE),
    ),
    # the smallest change for the paper's stall: the gel continues along the walls (the chamber is long; the field of
    # view sees a section), modelled by mirror planes at the top and bottom rows (they keep their y, never "release")
    "pinned-long": SimScene(
        "pinned-long",
        motors=MotorParams(fraction=DETACH_MOTOR_FRACTION),
        walls=WallParams(f_depin_h=148.0, f_depin_v=74.0, mirror_rows=True),
    ),
    "ci-free": SimScene("ci-free", size=8, duration=300.0, motors=_CI_MOTORS, walls=WallParams(pinned=False)),
    "ci-pinned": SimScene("ci-pinned", size=8, duration=300.0, motors=_CI_MOTORS, walls=_TABLE_WALLS),
    "ci-pinned-detach": SimScene(
        "ci-pinned-detach",
        size=8,
        duration=300.0,
        motors=_CI_MOTORS,
        walls=WallParams(f_depin_h=148.0 * 0.35, f_depin_v=74.0 * 0.35),
    ),
}


def get_scene(
    name: str, *, size: int | None = None, duration: float | None = None, seed: int | None = None, **overrides
) -> SimScene:
    """A named scene, optionally with another size, duration (time units), seed or field."""
    if name not in SCENES:
        raise bad_value("scene", name, f"choose one of {sorted(SCENES)}")
    sc = SCENES[name]
    changes = {k: v for k, v in (("size", size), ("duration", duration), ("seed", seed)) if v is not None}
    changes.update(overrides)
    try:
        return replace(sc, **changes)
    except TypeError as err:
        raise bad_value("override", sorted(overrides), f"use fields of SimScene ({err})") from None


def rescaled_scene(name: str, spacing: float, *, size: int, duration_s: float, seed: int = 0) -> tuple[SimScene, float]:
    """A scene on a finer lattice, the same gel: every constant of the paper's table re-derived at l0' = l0 / spacing.

    The paper's red note ("we have separately simulated systems with a smaller lattice spacing ... no meaningful
    difference"). Physical quantities stay (filament radius r = 2.7 nm, kappa, eta, motor step 5 nm, k_on, tau_d in
    seconds, motors per filament length); their nondimensional values at the new spacing (s = ``spacing``):
    k_stretch = 1e-2 * 8 (l0'/r)^2 = 800 / s^2, alpha = 0.025 / s^2 (1/length^2), gamma from ln(l0' / 2r)
    (Howard's cylinder drags), delta = 0.0185 s, time unit 0.12 s / s^4 (t ~ l0^4), k_on = 0.024 / s^4,
    tau_d = 1000 s^4, the motor fraction of crosslinkers / s (a finer lattice has s times more filament length
    per area and s^2 times more crosslinkers), the depinning thresholds (a force per node) / s^2 (force unit
    k_bend / l0 ~ l0^-2). ``size`` is the lattice side at the new spacing (s times the original for the same gel).

    Returns
    -------
    (SimScene, time_unit_s)
        The scene (its ``duration`` in its own time units) and the seconds one of them lasts.
    """
    s = float(spacing)
    if not s > 0:
        raise bad_value("spacing", spacing, "give the factor l0 / l0' > 0 (1.5: a 1.5x finer lattice)")
    base = get_scene(name)
    ln0, ln1 = np.log(50.0), np.log(50.0 / s)  # ln(l0 / 2r) at the table's spacing and at the new one
    mech = replace(
        base.mech,
        k_stretch=base.mech.k_stretch / s**2,
        alpha=base.mech.alpha / s**2,
        gamma_par=float(base.mech.gamma_par * (ln0 - 0.2) / (ln1 - 0.2)),
        gamma_perp=float(base.mech.gamma_perp * (ln0 + 0.84) / (ln1 + 0.84)),
    )
    motors = replace(
        base.motors, delta=base.motors.delta * s, k_on=base.motors.k_on / s**4, tau_d=base.motors.tau_d * s**4,
        fraction=base.motors.fraction / s,
    )
    walls = replace(base.walls, f_depin_h=base.walls.f_depin_h / s**2, f_depin_v=base.walls.f_depin_v / s**2)
    unit = TIME_UNIT_S / s**4
    sc = replace(base, name=f"{name}@l0/{s:g}", size=int(size), duration=duration_s / unit, seed=seed, mech=mech,
                 motors=motors, walls=walls)
    return sc, unit
