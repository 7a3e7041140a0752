"""Time integrators (hnf_cli.applications.integrators) against exact solutions: the
order of accuracy on du/dt = lambda u, the closed-form amplification factors, and
exact advection of the smooth pulse in Fourier space and on the grid."""

from __future__ import annotations

import cmath

import numpy as np
import pytest

from hnf_cli.applications import advection as adv
from hnf_cli.applications import integrators
from hnf_cli.applications.integrators import Scheme
from hnf_cli.errors import HnfUsageError

LAMBDA = complex(-1.0, 2.0)


def _solve(scheme: Scheme, dt: float, t: float = 1.0) -> complex:
    y = 1.0 + 0.0j
    for _ in range(int(round(t / dt))):
        y = integrators.step(y, dt, values=lambda u: u, rate=lambda u: LAMBDA * u, fit=lambda target, warm: target,
                             scheme=scheme)
    return y


@pytest.mark.parametrize(("scheme", "order"), [(Scheme("euler"), 1), (Scheme("midpoint", 1), 1),
                                               (Scheme("midpoint", 2), 2), (Scheme("midpoint", 3), 2),
                                               (Scheme("midpoint", 30), 2), (Scheme("rk4"), 4)])
def test_order_of_accuracy_on_a_linear_ode(scheme, order):
    """Global error at t = 1 of du/dt = lambda u, u(0) = 1 (exact exp(lambda t)):
    halving dt divides it by 2^order."""
    exact = cmath.exp(LAMBDA)
    errors = [abs(_solve(scheme, dt) - exact) for dt in (0.02, 0.01)]
    assert errors[0] / errors[1] == pytest.approx(2.0**order, rel=0.1)


def test_amplification_factors_in_closed_form():
    z = np.array([0.3j, -0.2 + 0.1j, 1.5j])
    np.testing.assert_allclose(integrators.amplification(z, Scheme("euler")), 1 + z)
    np.testing.assert_allclose(integrators.amplification(z, Scheme("midpoint", 3)), 1 + z + z**2 / 2 + z**3 / 4)
    np.testing.assert_allclose(integrators.amplification(z, Scheme("midpoint", 80)), (1 + z / 2) / (1 - z / 2))
    np.testing.assert_allclose(integrators.amplification(z, Scheme("rk4")),
                               1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)
    # on the imaginary axis (pure advection): Euler amplifies, RK4 and 3 midpoint iterations damp
    y = np.linspace(0.01, 1.5, 50) * 1j
    assert (abs(integrators.amplification(y, Scheme("euler"))) > 1).all()
    assert (abs(integrators.amplification(y, Scheme("rk4"))) < 1).all()
    assert (abs(integrators.amplification(y, Scheme("midpoint", 3))) < 1).all()


def test_fits_per_step_and_bad_names():
    assert [Scheme(n, 3).fits_per_step for n in ("euler", "midpoint", "rk4")] == [1, 3, 4]
    with pytest.raises(HnfUsageError, match="unknown integrator"):
        Scheme("leapfrog").validated()
    with pytest.raises(HnfUsageError, match="fixed-point"):
        Scheme("midpoint", 0).validated()


def test_exact_advection_of_the_pulse_in_fourier_space_has_the_schemes_orders():
    """sigma = 0: the exact spatial derivative, so the error is the integrator's alone;
    the MSE at t = 0.5 s falls 4x (order 1) for Euler and 16x (order 2) for midpoint
    when dt halves, and RK4 is far more accurate than both."""
    mse = {}
    for name in ("euler", "midpoint", "rk4"):
        mse[name] = [adv.spectral_ideal(0.0, steps=int(round(0.5 / dt)), dt=dt, resolution=32,
                                        scheme=Scheme(name, 3)).mse[-1] for dt in (0.05, 0.025)]
    assert mse["euler"][0] / mse["euler"][1] == pytest.approx(4.0, rel=0.3)
    assert mse["midpoint"][0] / mse["midpoint"][1] == pytest.approx(16.0, rel=0.2)
    assert mse["rk4"][0] < 1e-3 * mse["midpoint"][0]
    assert mse["midpoint"][0] < 1e-2 * mse["euler"][0]


def test_spectral_euler_is_spectral_ideal_with_euler():
    a = adv.spectral_euler(0.02, steps=4, resolution=32)
    b = adv.spectral_ideal(0.02, steps=4, resolution=32, scheme=Scheme("euler"))
    assert a.mse == b.mse


@pytest.mark.parametrize("name", ["midpoint", "rk4"])
def test_grid_solver_with_each_integrator_follows_the_pulse_and_keeps_the_boundary(name):
    """Upwind in space is first order: whatever the integrator, the MSE at 1 s is of
    the size of forward Euler's and falls at least 2x when h halves (4x asymptotically);
    the boundary stays 0."""
    coarse = adv.fd_advection(resolution=33, steps=20, scheme=Scheme(name, 3))
    fine = adv.fd_advection(resolution=65, steps=20, scheme=Scheme(name, 3))
    euler = adv.fd_advection(resolution=65, steps=20)
    assert 0.3 < fine.mse[-1] / euler.mse[-1] < 3.0
    assert 1.8 < coarse.mse[-1] / fine.mse[-1] < 5.0
    u = np.random.default_rng(0).random((9, 9))
    out = adv.upwind_step(u, h=0.25, dt=0.05, scheme=Scheme(name, 3))
    assert out[0].max() == out[-1].max() == out[:, 0].max() == out[:, -1].max() == 0.0


def test_stability_rule_for_sigma_matches_the_closed_form_bound():
    """|a.k| exp(-sigma^2 k^2 / 2) peaks at |k| = 1/sigma, so no mode grows iff
    dt |a| exp(-1/2) / sigma <= y*, the stability limit on the imaginary axis: 2 for three
    midpoint iterations (|R(iy)|^2 = 1 - y^4/4 + y^6/16), 2 sqrt(2) for RK4."""
    c = adv.DT * np.hypot(*adv.VELOCITY) * np.exp(-0.5)
    for scheme, limit in ((Scheme("midpoint", 3), 2.0), (Scheme("rk4"), 2 * np.sqrt(2))):
        bound = c / limit
        assert adv.max_amplification(bound * 1.01, scheme=scheme) <= 1.0 + 1e-12
        assert adv.max_amplification(bound * 0.99, scheme=scheme) > 1.0
    assert adv.stable_sigma(scheme=Scheme("midpoint", 3)) == 0.01
    assert adv.stable_sigma(scheme=Scheme("rk4")) == 0.005
    with pytest.raises(HnfUsageError, match="stable"):
        adv.stable_sigma(scheme=Scheme("euler"))
