"""2D advection core (hnf_cli.applications.advection): the Euler update on the analytic
pulse, one refit step of a tiny field, and the upwind grid solver."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from hnf_cli.applications import advection as adv
from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.field import HybridField


def _points(n: int = 4096, seed: int = 0) -> torch.Tensor:
    return adv.sample_square(n, torch.Generator().manual_seed(seed)).double()


def test_analytic_solution_translates_the_pulse():
    x = torch.tensor([[-0.6, -0.6], [-0.35, -0.35], [0.65, 0.65]], dtype=torch.float64)
    torch.testing.assert_close(adv.analytic_solution(x[:1], 0.0), torch.ones(1, dtype=torch.float64))
    torch.testing.assert_close(adv.analytic_solution(x[1:2], 1.0), torch.ones(1, dtype=torch.float64))
    torch.testing.assert_close(adv.analytic_solution(x[2:], 5.0), torch.ones(1, dtype=torch.float64))
    # one standard deviation away: exp(-1/2)
    y = torch.tensor([[-0.5, -0.6]], dtype=torch.float64)
    torch.testing.assert_close(adv.analytic_solution(y, 0.0), torch.tensor([0.6065306597], dtype=torch.float64))


@pytest.mark.parametrize("method", ["ad", "polyfit"])
def test_one_euler_step_of_the_analytic_pulse_moves_it_as_the_exact_solution(method):
    """u - dt a.grad u against u(x - a dt): the local error of forward Euler is
    dt^2/2 (a.grad)^2 u, at most 0.05^2/2 * 0.125 * 100 = 1.56e-2 for this pulse, and
    quarters when dt halves."""
    pts = _points()
    options = {"sigma": 2e-3, "k": 128, "sampler": "sobol"} if method == "polyfit" else {}
    errors = []
    for dt in (0.05, 0.025):
        target = adv.euler_target(adv.gaussian_pulse, pts, method=method, dt=dt, **options)
        errors.append(float((target - adv.analytic_solution(pts, dt)).abs().max()))
    assert errors[0] < 1.65e-2
    assert errors[1] == pytest.approx(errors[0] / 4, rel=0.15)


def test_zero_extension_is_zero_outside_the_square():
    u = adv.zero_extended(lambda x: torch.ones(x.shape[0], dtype=x.dtype))
    x = torch.tensor([[0.0, 0.0], [1.0, -1.0], [1.01, 0.0], [0.0, -1.2]])
    torch.testing.assert_close(u(x), torch.tensor([1.0, 1.0, 0.0, 0.0]))


def test_one_refit_step_of_a_tiny_field_moves_the_pulse_as_the_analytic_solution():
    """One step of dt = 0.05 on a tiny fitted field: the refit lands on its Euler
    target and much closer to the exact u(t = dt) than the unmoved field."""
    torch.manual_seed(0)
    field = HybridField(adv.advection_field_config(levels=3, min_res=8, max_res=32, hidden=32))
    refit = adv.RefitConfig(iters=60, points=2**12, batch=2**11, boundary_points=128, init_iters=200,
                            lr=2e-3, init_lr=1e-2)
    adv.fit_initial_condition(field, refit, seed=0)
    assert adv.field_mse(field, 0.0) < 2e-5
    previous = copy.deepcopy(field)
    grid = adv.grid_points(65).float()
    target = adv.euler_target(adv.zero_extended(previous), grid, method="polyfit", sigma=0.01, k=64, sampler="sobol")
    with torch.no_grad():
        moved = float(torch.mean((previous(grid) - target) ** 2))
    loss = adv.advection_step(field, method="polyfit", sigma=0.01, k=64, sampler="sobol", refit=refit, seed=1)
    assert loss < 2e-5
    with torch.no_grad():
        assert float(torch.mean((field(grid) - target) ** 2)) < 0.1 * moved
    assert adv.field_mse(field, adv.DT) < 0.2 * adv.field_mse(previous, adv.DT)


def test_fd_grid_solver_follows_the_analytic_solution_and_converges():
    coarse = adv.fd_advection(resolution=33, steps=20)
    fine = adv.fd_advection(resolution=65, steps=20, snapshot_steps=[20], image_resolution=33)
    assert coarse.times[-1] == pytest.approx(1.0)
    assert fine.mse[0] < 1e-8 and fine.mse[-1] < 1e-3
    # first order in h: halving h roughly halves the error (MSE / 4)
    assert 2.5 < coarse.mse[-1] / fine.mse[-1] < 5.0
    assert fine.mse == sorted(fine.mse)  # numerical dissipation only accumulates
    snap = fine.snapshots[1.0]
    assert snap.shape == (33, 33) and snap[0].max() == 0.0 and snap[:, -1].max() == 0.0


def test_fd_grid_solver_refuses_an_unstable_grid():
    with pytest.raises(HnfUsageError, match="Courant"):
        adv.fd_advection(resolution=129, steps=1)


def test_upwind_step_keeps_the_dirichlet_boundary():
    u = torch.rand(9, 9, generator=torch.Generator().manual_seed(0), dtype=torch.float64).numpy()
    out = adv.upwind_step(u, h=0.25, dt=0.05)
    assert out[0].max() == out[-1].max() == out[:, 0].max() == out[:, -1].max() == 0.0


def test_spectral_euler_reproduces_one_exact_euler_step():
    """Without smoothing, one spectral step is u - dt a.grad u with the exact gradient."""
    run = adv.spectral_euler(0.0, steps=1, resolution=128)
    s = torch.linspace(-1.0, 1.0, 129, dtype=torch.float64)[:-1]
    gx, gy = torch.meshgrid(s, s, indexing="ij")
    pts = torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=1)
    target = adv.euler_target(adv.gaussian_pulse, pts, method="ad")
    expected = float(torch.mean((target - adv.analytic_solution(pts, adv.DT)) ** 2))
    assert run.mse[0] < 1e-20
    assert run.mse[1] == pytest.approx(expected, rel=1e-3)  # the pulse is periodic only to ~3e-4


def test_one_midpoint_and_rk4_step_of_a_tiny_field_beat_forward_euler():
    """One step of dt = 0.2 from the same fitted field: forward Euler's local error
    (dt^2/2 (a.grad)^2 u, up to 0.25) dominates its MSE against the exact u(t = dt);
    the implicit midpoint rule (3 fixed-point refits; local error O(dt^3)) and RK4
    (4 refits; O(dt^5)) are at least 5x closer."""
    from hnf_cli.applications.integrators import Scheme

    torch.manual_seed(0)
    field = HybridField(adv.advection_field_config(levels=3, min_res=8, max_res=32, hidden=32))
    refit = adv.RefitConfig(iters=60, points=2**12, batch=2**11, boundary_points=128, init_iters=200,
                            lr=2e-3, init_lr=1e-2)
    adv.fit_initial_condition(field, refit, seed=0)
    mse = {}
    for name in ("euler", "midpoint", "rk4"):
        moved = copy.deepcopy(field)
        loss = adv.advection_step(moved, method="polyfit", dt=0.2, sigma=0.01, k=64, sampler="sobol", refit=refit,
                                  seed=1, scheme=Scheme(name, 3))
        mse[name] = adv.field_mse(moved, 0.2)
        assert loss < 1e-3
    assert mse["midpoint"] < mse["euler"] / 5  # measured 2.7e-5 against 5.1e-4
    assert mse["rk4"] < mse["euler"] / 5  # measured 2.2e-5


def test_a_diverging_refit_target_is_reported_as_nan():
    field = HybridField(adv.advection_field_config(levels=2, min_res=4, max_res=8, hidden=8))
    with torch.no_grad():
        next(field.parameters()).fill_(float("nan"))
    refit = adv.RefitConfig(iters=2, points=64, batch=32, boundary_points=8)
    assert math.isnan(adv.advection_step(field, method="ad", refit=refit))
