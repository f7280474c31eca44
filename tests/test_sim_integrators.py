"""Integrators: order, energy descent, explicit stability limit, step halving, registry."""

import numpy as np
import pytest

from gelstream.errors import ConfigError
from gelstream.sim.integrators import (
    INTEGRATORS,
    IntegrationError,
    explicit_stability_limit,
    make_integrator,
)
from gelstream.sim.network import build_network
from gelstream.sim.system import System
from gelstream.sim.walls import WallParams

FREE = WallParams(pinned=False)


def _relaxing(size=5, seed=4):
    net = build_network(size, seed=seed)
    rng = np.random.default_rng(seed)
    x0 = net.positions + 0.03 * rng.standard_normal(net.positions.shape)
    rest = 1.0 - 0.03 * rng.random(net.n_edges)
    return net, x0, rest


SPAN = 4.0


@pytest.fixture(scope="module")
def reference():
    """A network relaxed past its fast transients (order is asymptotic only once they decayed)."""
    net, x0, rest = _relaxing()
    s = System(net, walls=FREE, rest=rest.copy())
    x1 = make_integrator("backward_euler", s, dt=0.01, newton_tol=1e-12).advance(x0, 0.0, 2.0)
    xr = make_integrator("explicit_euler", s, dt=2e-5).advance(x1, 0.0, SPAN)
    return net, x1, rest, xr


def _error(method, dt, reference, **kw):
    net, x0, rest, xr = reference
    s = System(net, walls=FREE, rest=rest.copy())
    x = make_integrator(method, s, dt=dt, **kw).advance(x0, 0.0, SPAN)
    return float(np.sqrt(np.mean((x - xr) ** 2)))


@pytest.mark.parametrize(
    ("method", "dts"),
    [
        ("backward_euler", (0.2, 0.1)),
        ("bdf2", (0.2, 0.1)),
        ("explicit_euler", (4e-4, 2e-4)),
    ],
)
def test_halving_the_step_cuts_the_error_as_the_order_says(method, dts, reference):
    kw = {} if method == "explicit_euler" else {"newton_tol": 1e-11}
    e1, e2 = (_error(method, dt, reference, **kw) for dt in dts)
    order = INTEGRATORS[method].order
    ratio = e1 / e2
    assert 2**order * 0.75 < ratio < 2**order * 1.35, (e1, e2, ratio)


@pytest.mark.parametrize("method", ["backward_euler", "bdf2", "explicit_euler"])
def test_potential_never_increases_without_motors(method):
    net, x0, rest = _relaxing(size=6, seed=7)
    s = System(net, walls=WallParams(f_depin_h=np.inf, f_depin_v=np.inf), rest=rest.copy())
    dt = 5e-4 if method == "explicit_euler" else 0.5
    integ = make_integrator(method, s, dt=dt)
    x, t = x0, 0.0
    v_prev = s.potential(x)
    for _ in range(20):
        x = integ.advance(x, t, t + 0.5)
        t += 0.5
        v = s.potential(x)
        assert v <= v_prev + 1e-12 * abs(v_prev)
        v_prev = v
    assert v_prev < 0.5 * s.potential(x0)


def test_pinned_nodes_do_not_move():
    net, x0, rest = _relaxing(size=6, seed=1)
    s = System(net, walls=WallParams(f_depin_h=np.inf, f_depin_v=np.inf), rest=rest.copy())
    for method, dt in (("backward_euler", 0.25), ("explicit_euler", 5e-4)):
        x = make_integrator(method, s, dt=dt).advance(x0, 0.0, 0.5)
        np.testing.assert_array_equal(x[s.pinned], x0[s.pinned])
        assert np.abs(x[~s.pinned] - x0[~s.pinned]).max() > 1e-4


def test_explicit_limit_estimate_matches_paper_value():
    net = build_network(14, seed=0)
    s = System(net, walls=FREE)
    limit = explicit_stability_limit(s, net.positions)
    assert 7.0e-4 < limit < 9.0e-4  # the paper's stiffnesses: about 7.9e-4


def test_step_above_explicit_limit_is_detected():
    net, x0, rest = _relaxing(size=8, seed=2)
    s = System(net, walls=FREE, rest=rest.copy())
    with pytest.raises(IntegrationError, match="stability limit"):
        make_integrator("explicit_euler", s, dt=1.0e-3).advance(x0, 0.0, 1.0)
    # without the a-priori estimate the run-time detector catches the bounded oscillation
    s = System(net, walls=FREE, rest=rest.copy())
    with pytest.raises(IntegrationError, match="unstable"):
        make_integrator("explicit_euler", s, dt=1.0e-3, check_stability=False).advance(x0, 0.0, 20.0)
    # just below the limit: no alarm
    s = System(net, walls=FREE, rest=rest.copy())
    x = make_integrator("explicit_euler", s, dt=7.0e-4, check_stability=False).advance(x0, 0.0, 2.0)
    assert np.all(np.isfinite(x))


def test_newton_failure_halves_the_step_then_gives_up():
    net, x0, rest = _relaxing()
    s = System(net, walls=FREE, rest=rest.copy())
    integ = make_integrator("backward_euler", s, dt=0.5, max_iter=0, dt_min=0.01)
    with pytest.raises(IntegrationError, match="dt_min"):
        integ.advance(x0, 0.0, 1.0)
    assert integ.stats["halvings"] >= 5


def test_short_last_step_lands_on_the_end_time(reference):
    net, x0, rest, _ = reference
    s = System(net, walls=FREE, rest=rest.copy())
    integ = make_integrator("backward_euler", s, dt=0.3, newton_tol=1e-12)
    x = integ.advance(x0, 0.0, 1.0)  # 0.3 + 0.3 + 0.3 + 0.1
    assert integ.stats["steps"] == 4 and integ.stats["halvings"] == 0
    s2 = System(net, walls=FREE, rest=rest.copy())
    y = make_integrator("backward_euler", s2, dt=0.3, newton_tol=1e-12, predictor=False).advance(x0, 0.0, 0.9)
    y = make_integrator("backward_euler", s2, dt=0.1, newton_tol=1e-12).advance(y, 0.9, 1.0)
    np.testing.assert_allclose(x, y, atol=1e-9)


def test_registry_rejects_unknown_names_and_bad_steps():
    net, _, _ = _relaxing()
    s = System(net)
    with pytest.raises(ConfigError, match="choose one of"):
        make_integrator("rk45", s, dt=0.1)
    with pytest.raises(ConfigError, match="dt"):
        make_integrator("backward_euler", s, dt=0.0)
    assert make_integrator(INTEGRATORS["bdf2"], s, dt=0.1).name == "bdf2"


@pytest.mark.slow
def test_backward_euler_within_one_percent_of_explicit_on_a_loaded_pinned_network():
    from gelstream.sim.motors import MotorSchedule
    from gelstream.sim.scenes import get_scene
    from gelstream.sim.simulate import simulate

    sc = get_scene("pinned", size=20, duration=120.0, seed=3)
    system, x0, sched = sc.build()
    warm = list(simulate(system, x0, sched, t_end=100.0, record_every=100.0, dt=0.125))[-1].x
    m = sched.times >= 100.0
    short = MotorSchedule(sched.times[m] - 100.0, sched.edges[m])
    runs = {}
    for method, dt in (("explicit_euler", 1e-4), ("backward_euler", 0.25)):
        s = system.copy()
        snaps = list(simulate(s, warm, short, t_end=20.0, record_every=1.0, integrator=method, dt=dt))
        runs[method] = np.array([a.x for a in snaps])
    ref = runs["explicit_euler"]
    disp = np.sqrt(np.mean(np.sum((ref[-1] - warm) ** 2, 1)))
    err = np.sqrt(np.mean(np.sum((runs["backward_euler"] - ref) ** 2, 2))) / disp
    assert err < 0.01


def test_single_precision_factors_take_the_same_steps_as_double_ones():
    """The chord iteration only needs an approximate inverse: float32 factors change nothing beyond newton_tol."""
    from gelstream.sim.scenes import get_scene
    from gelstream.sim.simulate import simulate

    out = {}
    for single in (False, True):
        sc = get_scene("ci-pinned-detach", duration=150.0)
        system, x0, sched = sc.build()
        integ = make_integrator("backward_euler", system, dt=sc.dt, dt_max=sc.dt_max, lu_single=single)
        snaps = list(simulate(system, x0, sched, t_end=150.0, record_every=50.0, integrator=integ, motors=sc.motors))
        out[single] = (np.array([s.x for s in snaps]), dict(integ.stats), np.isfinite(system.depin_time).sum())
    (x64, st64, rel64), (x32, st32, rel32) = out[False], out[True]
    assert rel64 == rel32 > 0  # walls let go in both, the same nodes' count
    assert st32["steps"] == st64["steps"] and abs(st32["solves"] - st64["solves"]) <= 0.02 * st64["solves"]
    assert np.max(np.abs(x32 - x64)) < 2e-5  # newton_tol
