"""Stress model, activity, decay-rate fits, t_relax and the (G, eta, zeta, beta) fit."""

import numpy as np
import pytest

from gelstream.analysis.stress import (
    activity,
    activity_from_moments,
    decay_rate,
    decay_rates_around,
    fit_stress_model,
    moments,
    stress,
    t_relax,
)
from gelstream.errors import ConfigError


def test_stress_formula_and_activity():
    rng = np.random.default_rng(0)
    eps = rng.normal(size=(8, 8)) * 0.01
    rate = rng.normal(size=(8, 8)) * 1e-4
    t = 30.0
    s = stress(eps, rate, t, G=2.0, eta=100.0, zeta=5.0, beta_per_s=0.02)
    np.testing.assert_allclose(s, 2 * eps + 100 * rate + 5 * np.exp(-0.02 * t) * eps)
    assert activity(s) == pytest.approx(np.mean(s**2))
    # before uncaging there is no active term
    np.testing.assert_allclose(stress(eps, rate, -5.0, G=2.0, eta=100.0, zeta=5.0), 2 * eps + 100 * rate)


def test_activity_nan_safe():
    a = np.array([np.nan, 1.0, 2.0])
    assert activity(a) == pytest.approx(2.5)
    assert np.isnan(activity(np.full(3, np.nan)))
    assert np.isnan(moments(np.full(3, np.nan), np.ones(3)).ee)


def test_activity_from_moments_equals_field_activity():
    rng = np.random.default_rng(1)
    eps = rng.normal(size=100) * 0.02
    rate = rng.normal(size=100) * 1e-3
    mo = moments(eps, rate)
    for t in (0.0, 10.0, 300.0):
        direct = activity(stress(eps, rate, t))
        via = activity_from_moments(np.array([t]), mo.ee, mo.ed, mo.dd, G=1.0, eta=250.0, zeta=10.0, beta_per_s=0.01)
        assert via[0] == pytest.approx(direct, rel=1e-12)


def test_t_relax_paper_definition():
    # Pi = eta beta / G, zeta' = zeta / G
    assert t_relax(G=1.0, eta=250.0, zeta=10.0, beta_per_s=0.01) == pytest.approx(2.5 / (1 - 10))
    assert t_relax(G=20.0, eta=250.0, zeta=10.0, beta_per_s=0.01) == pytest.approx((250 * 0.01 / 20) / 0.5)
    assert t_relax(G=10.0, zeta=10.0) == float("inf")
    with pytest.raises(ConfigError, match="G"):
        t_relax(G=0.0)


def test_decay_rate_recovers_exponentials_and_handles_bad_data():
    t = np.linspace(0, 100, 50)
    y = 3.0 * np.exp(-0.05 * t)
    fit = decay_rate(t, y)
    assert fit.rate_per_s == pytest.approx(0.05, rel=1e-9) and fit.amplitude == pytest.approx(3.0)
    y2 = y.copy()
    y2[::5] = np.nan
    y2[1] = -1.0
    assert decay_rate(t, y2).rate_per_s == pytest.approx(0.05, rel=1e-9)
    assert np.isnan(decay_rate(t[:2], y[:2]).rate_per_s)
    assert np.isnan(decay_rate(np.full(5, 1.0), np.ones(5)).rate_per_s)


def test_decay_rates_before_and_after_detachment():
    t = np.arange(0, 200.0, 2.0)
    te = 100.0
    y = np.where(t < te, 1.0 * np.exp(-0.01 * t), 5.0 * np.exp(-0.05 * (t - te)))
    before, after = decay_rates_around(t, y, te)
    assert before.rate_per_s == pytest.approx(0.01, rel=1e-6)
    assert after.rate_per_s == pytest.approx(0.05, rel=1e-6)


def test_fit_recovers_parameters_from_model_activity():
    rng = np.random.default_rng(2)
    t = np.linspace(0, 600, 120)
    # moment series of a plausible run: strain grows, rate decays
    ee = (0.05 * (1 - np.exp(-t / 150))) ** 2 + 1e-6
    dd = (0.05 / 150 * np.exp(-t / 150)) ** 2 * (1 + 0.1 * rng.random(t.size))
    ed = 0.5 * np.sqrt(ee * dd)
    true = dict(G=2.0, eta=300.0, zeta=8.0, beta_per_s=0.008)
    target = activity_from_moments(t, ee, ed, dd, **true)
    fit = fit_stress_model(t, ee, ed, dd, target, initial=(1.0, 250.0, 10.0, 0.01))
    assert fit.success and fit.rel_rms < 1e-6
    for k in true:
        assert getattr(fit, k) == pytest.approx(true[k], rel=1e-3)
    with pytest.raises(ConfigError, match="target"):
        fit_stress_model(t[:3], ee[:3], ed[:3], dd[:3], target[:3])


def test_tensor_model_on_exact_uniaxial_steps_matches_the_analytic_tensor():
    # F_step = diag(0.97, 1) n times: the accumulated Green-Lagrange tensor is Exx = (0.97^(2n) - 1)/2, the rest 0;
    # sigma_xx = (G + zeta e^(-beta t)) Exx + eta dExx/dt and activity = sigma_xx^2
    from gelstream.analysis.online import OnlineAnalysis
    from gelstream.tests.strain_truth import CASES, affine_field

    dt, G, eta, zeta, beta = 2.0, 1.0, 250.0, 10.0, 0.01
    oa = OnlineAnalysis(interval_s=dt, stress_tensor=True, intermittency=False, boundary_strain=False,
                        G=G, eta=eta, zeta=zeta, beta_per_s=beta)
    scalar = OnlineAnalysis(interval_s=dt, intermittency=False, boundary_strain=False)
    for n in range(1, 6):
        f = affine_field(CASES["uniaxial"], n=24)
        m = oa.update(f, None, index=n, time_s=dt * n).metrics
        ms = scalar.update(f, None, index=n, time_s=dt * n).metrics
        exx = 0.5 * (0.97 ** (2 * n) - 1)
        rate = (exx - 0.5 * (0.97 ** (2 * (n - 1)) - 1)) / dt
        a = G + zeta * np.exp(-beta * dt * n)
        assert m["activity"] == pytest.approx((a * exx + eta * rate) ** 2, rel=2e-3)
        # the scalar model uses 0.5 ln J = 0.5 n ln 0.97 instead: another number for the same motion
        eps = 0.5 * n * np.log(0.97)
        assert ms["activity"] == pytest.approx((a * eps + eta * 0.5 * np.log(0.97) / dt) ** 2, rel=2e-3)
    assert m["linear_contractility"] == pytest.approx(0.5 * (0.97**2 - 1), rel=1e-3)  # <Exx + Eyy> of one step
    assert oa.series()["m_ee"][-1] == pytest.approx(exx**2, rel=2e-3)  # <eps:eps>, for the fit of (G, eta, zeta, beta)
