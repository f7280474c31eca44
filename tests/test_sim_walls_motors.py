"""Depinning at the threshold, all walls letting go at once, motor schedule statistics."""

import numpy as np
import pytest

from gelstream.sim import motors as mot
from gelstream.sim import walls
from gelstream.sim.integrators import IntegrationError, make_integrator
from gelstream.sim.motors import MotorParams, MotorSchedule
from gelstream.sim.network import build_network
from gelstream.sim.scenes import get_scene
from gelstream.sim.simulate import simulate
from gelstream.sim.system import System
from gelstream.sim.walls import WallParams


def test_force_exactly_at_threshold_holds_and_just_above_releases():
    wp = WallParams(f_depin_h=148.0, f_depin_v=74.0)
    f = np.array(
        [[148.0, 0.0], [np.nextafter(148.0, np.inf), 0.0], [-148.0, 74.0], [0.0, -np.nextafter(74.0, 99)], [1e6, 1e6]]
    )
    pinned = np.array([True, True, True, True, False])
    expect = walls.release_reference(f, pinned, wp)
    times = np.full(5, np.nan)
    n = walls.release(f, pinned, wp, 3.5, times)
    np.testing.assert_array_equal(expect, [False, True, False, True, False])
    assert n == 2
    np.testing.assert_array_equal(pinned, [True, False, True, False, False])
    np.testing.assert_array_equal(np.isnan(times), [True, False, True, False, True])
    assert times[1] == times[3] == 3.5


def test_bad_thresholds_are_rejected():
    with pytest.raises(ValueError, match="f_depin_h"):
        WallParams(f_depin_h=float("nan"))
    with pytest.raises(ValueError, match="f_depin_v"):
        WallParams(f_depin_v=-1.0)


def _prestressed(size=6, seed=0):
    net = build_network(size, seed=seed)
    rng = np.random.default_rng(seed)
    rest = 1.0 - 0.05 * rng.random(net.n_edges)
    return net, rest


@pytest.mark.parametrize("method", ["backward_euler", "explicit_euler"])
def test_all_walls_let_go_at_once(method):
    net, rest = _prestressed()
    s = System(net, walls=WallParams(f_depin_h=0.0, f_depin_v=0.0), rest=rest)
    n_wall = int(s.pinned.sum())
    empty = MotorSchedule(np.zeros(0), np.zeros(0, dtype=np.int64))
    dt = 5e-4 if method == "explicit_euler" else 0.25
    snaps = list(simulate(s, net.positions, empty, t_end=5.0, record_every=1.0, integrator=method, dt=dt))
    assert snaps[-1].n_pinned == 0
    released = s.depin_time[s.was_pinned]
    assert released.size == n_wall and np.all(released == 0.0)  # every wall node at the first check
    assert np.all(np.isfinite(snaps[-1].x))
    assert snaps[-1].energy_stretch < snaps[1].energy_stretch  # it relaxes freely afterwards


def test_walls_are_checked_right_after_a_motor_event():
    net, _ = _prestressed()
    s = System(net, walls=WallParams(f_depin_h=5.0, f_depin_v=5.0))
    wall_edge = int(np.flatnonzero(s.pinned[net.edges[:, 0]] | s.pinned[net.edges[:, 1]])[0])
    sched = MotorSchedule(np.array([1.25]), np.array([wall_edge]))
    list(
        simulate(
            s,
            net.positions,
            sched,
            t_end=2.0,
            record_every=1.0,
            integrator="backward_euler",
            dt=0.5,
            motors=MotorParams(delta=0.5),
        )
    )
    assert np.nanmin(s.depin_time) == 1.25


def test_infinite_threshold_never_releases_and_free_has_no_walls():
    net, rest = _prestressed()
    s = System(net, walls=WallParams(f_depin_h=np.inf, f_depin_v=np.inf), rest=rest)
    assert s.release_walls(net.positions, 0.0) == 0 and s.pinned.any()
    assert not System(net, walls=WallParams(pinned=False)).pinned.any()


def test_motor_schedule_statistics_and_grid():
    mp = MotorParams()
    n_xl, n_e, t_end = 1500, 3600, 3000.0
    s = mot.draw_schedule(n_xl, n_e, t_end, mp, seed=1)
    lam = mot.expected_events(n_xl, t_end, mp)
    assert lam == pytest.approx(0.024 * 150 * 1000 * (1 - np.exp(-3)))
    assert abs(s.times.size - lam) < 5 * np.sqrt(lam)
    assert np.all(np.diff(s.times) >= 0) and s.times.max() < t_end
    np.testing.assert_allclose(s.times / 0.5, np.round(s.times / 0.5), atol=1e-9)
    # the rate decays as exp(-t / tau_d): events in [0, 1000) vs [1000, 2000) ~ e
    a = np.count_nonzero(s.times < 1000)
    b = np.count_nonzero((s.times >= 1000) & (s.times < 2000))
    assert a / b == pytest.approx(np.e, rel=0.15)
    assert s.edges.min() >= 0 and s.edges.max() < n_e


def test_rest_lengths_are_clamped_and_counted():
    rest = np.array([1.0, 0.21, 0.5])
    mp = MotorParams(delta=0.1, rest_min=0.2)
    n = mot.apply_events(rest, np.array([0, 1, 1, 2]), mp)
    np.testing.assert_allclose(rest, [0.9, 0.2, 0.4])
    assert n == 1


def test_wall_force_from_the_wall_elements_equals_the_full_force():
    net, rest = _prestressed(size=7, seed=3)
    rng = np.random.default_rng(1)
    x = net.positions + 0.02 * rng.standard_normal(net.positions.shape)
    s = System(net, walls=WallParams(f_depin_h=np.inf, f_depin_v=np.inf), rest=rest)
    full = s.force(x)[s.pinned]
    s.release_walls(x, 0.0)
    np.testing.assert_allclose(s._f[s.pinned], full, atol=1e-12)


def test_detach_time_is_when_half_of_one_wall_let_go():
    t = np.array([1.0, 5.0, np.nan, 2.0, 7.0, 3.0, np.nan, np.nan])
    left, right = np.array([0, 1, 2, 3]), np.array([4, 5, 6, 7])
    assert walls.detach_time(t, [left, right]) == 2.0  # left: 1, 2 of 4
    assert walls.detach_time(t, [right]) == 7.0  # right: 3 then 7, two of four
    assert walls.detach_time(t, [np.array([2, 4, 6, 7])]) is None  # one of four
    assert walls.detach_time(t, []) is None


def test_snapshots_land_on_every_interval_and_the_end_despite_rounding():
    net, _ = _prestressed(size=5)
    s = System(net)
    empty = MotorSchedule(np.zeros(0), np.zeros(0, dtype=np.int64))
    every = 10.0 / 0.12  # 83.33..., six intervals in 500 do not add up exactly
    snaps = list(simulate(s, net.positions, empty, t_end=500.0, record_every=every, dt=0.5))
    assert len(snaps) == 7 and snaps[-1].t == 500.0
    np.testing.assert_allclose([a.t for a in snaps], np.linspace(0, 500, 7), atol=1e-9)
    assert len(list(simulate(s, net.positions, empty, t_end=0.0, record_every=1.0))) == 1


def test_mirror_rows_keep_their_y_and_move_in_x():
    sc = get_scene("ci-free", walls=WallParams(pinned=False, mirror_rows=True), duration=60.0)
    system, x0, sched = sc.build()
    held = system.y_fixed
    assert held.any() and not system.pinned.any()
    assert not np.isin(np.flatnonzero(held) * 2 + 1, system.free_dofs()).any()
    last = list(simulate(system, x0, sched, t_end=60.0, record_every=60.0, integrator="backward_euler",
                         dt=0.25, motors=sc.motors))[-1]
    assert np.array_equal(last.x[held, 1], x0[held, 1])
    assert np.max(np.abs(last.x[held, 0] - x0[held, 0])) > 1e-3
    assert np.max(np.abs(last.x[~held, 1] - x0[~held, 1])) > 1e-3
    with pytest.raises(IntegrationError, match="mirror_rows"):
        make_integrator("explicit_euler", system, dt=1e-4).advance(last.x, 60.0, 60.1)


def test_rescaled_scene_is_the_table_at_l0_and_follows_the_l0_powers():
    from gelstream.sim.scenes import TIME_UNIT_S, get_scene, rescaled_scene

    base = get_scene("pinned-detach")
    same, unit = rescaled_scene("pinned-detach", 1.0, size=40, duration_s=60.0)
    assert unit == TIME_UNIT_S and same.duration == pytest.approx(60.0 / TIME_UNIT_S)
    assert same.mech == base.mech and same.motors == base.motors and same.walls == base.walls
    fine, unit2 = rescaled_scene("pinned-detach", 2.0, size=80, duration_s=60.0)
    assert unit2 == pytest.approx(TIME_UNIT_S / 16)  # t ~ l0^4
    assert fine.mech.k_stretch == pytest.approx(200.0) and fine.motors.delta == pytest.approx(0.037)
    assert fine.motors.tau_d * unit2 == pytest.approx(base.motors.tau_d * TIME_UNIT_S)  # 120 s either way
    assert fine.motors.k_on / unit2 == pytest.approx(base.motors.k_on / TIME_UNIT_S)  # 0.2 per s either way
    # Howard's drag per length (units eta l0) grows as the cylinder gets stubbier: 2 pi / (ln(l0 / 2r) - 0.2)
    assert fine.mech.gamma_par == pytest.approx(base.mech.gamma_par * (np.log(50) - 0.2) / (np.log(25) - 0.2))
    assert fine.mech.gamma_perp == pytest.approx(base.mech.gamma_perp * (np.log(50) + 0.84) / (np.log(25) + 0.84))
    assert fine.walls.f_depin_h == pytest.approx(37.0)  # a force per node, unit k_bend / l0 ~ l0^-2
