"""AD, FD, GAD, SFD baselines and the curvature formulas (sphere, torus, circle)."""

from __future__ import annotations

import math

import pytest
import torch

from hnf_cli import operators as ops
from hnf_cli.errors import HnfUsageError

F64 = torch.float64


def smooth(x: torch.Tensor) -> torch.Tensor:
    return torch.sin(2 * x[:, 0]) * torch.cos(x[:, 1]) + torch.exp(0.5 * x[:, 2])


def smooth_grad(x: torch.Tensor) -> torch.Tensor:
    return torch.stack(
        [
            2 * torch.cos(2 * x[:, 0]) * torch.cos(x[:, 1]),
            -torch.sin(2 * x[:, 0]) * torch.sin(x[:, 1]),
            0.5 * torch.exp(0.5 * x[:, 2]),
        ],
        1,
    )


def points(n: int, m: int = 3, seed: int = 1) -> torch.Tensor:
    return torch.rand(n, m, generator=torch.Generator().manual_seed(seed), dtype=F64) * 2 - 1


def sphere_sdf(r: float):
    return lambda x: x.norm(dim=-1) - r


def on_sphere(n: int, r: float, m: int = 3, seed: int = 0) -> torch.Tensor:
    d = torch.randn(n, m, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return r * d / d.norm(dim=-1, keepdim=True)


R_MAJOR, R_MINOR = 0.6, 0.25


def torus_sdf(x: torch.Tensor) -> torch.Tensor:
    ring = torch.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2) - R_MAJOR
    return torch.sqrt(ring**2 + x[:, 2] ** 2) - R_MINOR


def on_torus(n_u: int = 5, n_v: int = 12):
    u, v = torch.meshgrid(
        torch.linspace(0, 2 * math.pi, n_u + 1, dtype=F64)[:-1] + 0.3,
        torch.linspace(0, 2 * math.pi, n_v + 1, dtype=F64)[:-1] + 0.1,
        indexing="ij",
    )
    u, v = u.reshape(-1), v.reshape(-1)
    rho = R_MAJOR + R_MINOR * torch.cos(v)
    pts = torch.stack([rho * torch.cos(u), rho * torch.sin(u), R_MINOR * torch.sin(v)], 1)
    mean = (R_MAJOR + 2 * R_MINOR * torch.cos(v)) / (2 * R_MINOR * rho)
    gauss = torch.cos(v) / (R_MINOR * rho)
    # principal curvatures: 1/r around the tube, cos(v)/rho around the axis
    k_tube, k_axis = torch.full_like(v, 1 / R_MINOR), torch.cos(v) / rho
    principal = torch.stack([torch.maximum(k_tube, k_axis), torch.minimum(k_tube, k_axis)], 1)
    return pts, mean, gauss, principal


# ---------------------------------------------------------------- gradients


def test_autodiff_exact():
    q = points(50)
    torch.testing.assert_close(ops.autodiff_gradient(smooth, q), smooth_grad(q), atol=1e-14, rtol=0)
    g, h = ops.autodiff_hessian(lambda x: (x**2).sum(1) + x[:, 0] * x[:, 2], q)
    torch.testing.assert_close(g, 2 * q + torch.stack([q[:, 2], 0 * q[:, 0], q[:, 0]], 1))
    expected = 2 * torch.eye(3, dtype=F64)
    expected[0, 2] = expected[2, 0] = 1.0
    torch.testing.assert_close(h, expected.expand(50, 3, 3))


def test_autodiff_create_graph_is_differentiable():
    theta = torch.tensor(2.0, dtype=F64, requires_grad=True)
    q = points(10)
    g = ops.autodiff_gradient(lambda x: theta * (x**2).sum(1), q, create_graph=True)
    (d,) = torch.autograd.grad(g.sum(), theta)
    torch.testing.assert_close(d, 2 * q.sum())
    assert not ops.autodiff_gradient(lambda x: theta * (x**2).sum(1), q).requires_grad


def test_finite_differences():
    q = points(50)
    torch.testing.assert_close(ops.finite_difference_gradient(smooth, q, h=1e-4), smooth_grad(q), atol=1e-7, rtol=0)
    g_err = (ops.finite_difference_gradient(smooth, q, h=1e-2) - smooth_grad(q)).abs().max()
    assert 1e-7 < g_err < 1e-3  # O(h^2) truncation


@pytest.mark.parametrize("m", [2, 3])
def test_fd_hessian_exact_on_quadratic(m):
    gen = torch.Generator().manual_seed(m)
    a = torch.randn(m, m, generator=gen, dtype=F64)
    a = a + a.T
    b = torch.randn(m, generator=gen, dtype=F64)

    def f(x):
        return 0.5 + x @ b + torch.einsum("ni,ij,nj->n", x, a, x)

    q = points(30, m)
    g, h = ops.finite_difference_hessian(f, q, h=1e-2)
    torch.testing.assert_close(g, b + 2 * q @ a, atol=1e-11, rtol=0)
    torch.testing.assert_close(h, (2 * a).expand(30, m, m), atol=1e-9, rtol=0)


def test_gad_matches_gradient():
    q = points(64)
    g = ops.gaussian_autodiff_gradient(smooth, q, sigma=1e-3, k=64, seed=0)
    assert (g - smooth_grad(q)).norm(dim=1).max() < 2e-3
    # it estimates the gradient of the Gaussian-smoothed field: exact on a quadratic
    gq = ops.gaussian_autodiff_gradient(lambda x: (x**2).sum(1), q, sigma=0.1, k=32, sampler="iid", seed=0)
    assert (gq - 2 * q).abs().max() < 0.2


def test_sfd_unbiased_and_sfd256_close():
    b = torch.tensor([0.3, -1.2, 0.8], dtype=F64)
    q = points(2048)
    one = ops.stochastic_finite_difference_gradient(lambda x: x @ b, q, h=1e-2, samples=1, seed=0)
    # one direction per query: m (v.g) v; unbiased (E[v v^T] = I/m) but noisy
    assert (one - b).norm(dim=1).mean() > 0.3
    torch.testing.assert_close(one.mean(0), b, atol=0.08, rtol=0)
    many = ops.stochastic_finite_difference_gradient(lambda x: x @ b, q[:256], h=1e-2, samples=256, seed=0)
    torch.testing.assert_close(many.mean(0), b, atol=0.02, rtol=0)
    assert (many - b).norm(dim=1).mean() < 0.2 * b.norm()
    sm = ops.gradient(smooth, q[:128], "sfd", h=1e-3, samples=256)
    assert (sm - smooth_grad(q[:128])).norm(dim=1).mean() < 0.25 * smooth_grad(q[:128]).norm(dim=1).mean()


@pytest.mark.parametrize("method", ["ad", "fd", "gad", "sfd", "polyfit"])
def test_dispatcher_gradients(method):
    q = points(32)
    kw = {"sigma": 1e-3, "h": 1e-3, "samples": 256, "k": 64}
    g = ops.gradient(smooth, q, method, **kw)
    assert g.shape == (32, 3) and g.dtype == F64
    tol = 0.25 if method == "sfd" else 5e-3
    assert (g - smooth_grad(q)).norm(dim=1).mean() < tol


@pytest.mark.parametrize("h", [0.0, -1e-3, float("nan")])
def test_bad_step(h):
    q = points(4)
    with pytest.raises(HnfUsageError, match="finite-difference step h must be a finite number > 0"):
        ops.finite_difference_gradient(smooth, q, h=h)
    with pytest.raises(HnfUsageError, match="step h"):
        ops.finite_difference_hessian(smooth, q, h=h)
    with pytest.raises(HnfUsageError, match="step h"):
        ops.stochastic_finite_difference_gradient(smooth, q, h=h)
    with pytest.raises(HnfUsageError, match="samples must be a positive integer"):
        ops.stochastic_finite_difference_gradient(smooth, q, h=0.1, samples=0)
    with pytest.raises(HnfUsageError, match="scalar field"):
        ops.finite_difference_gradient(lambda x: x, q, h=0.1)


def test_baselines_float32_and_seeds():
    q = points(64).float()
    for method, kw in [("fd", {"h": 1e-2}), ("gad", {"sigma": 1e-2, "k": 8}), ("sfd", {"h": 1e-2, "samples": 4})]:
        a = ops.gradient(smooth, q, method, seed=1, **kw)
        assert a.dtype == torch.float32
        assert torch.equal(a, ops.gradient(smooth, q, method, seed=1, **kw))
        if method != "fd":
            assert not torch.equal(a, ops.gradient(smooth, q, method, seed=2, **kw))


# ---------------------------------------------------------------- curvature


def test_curvature_formulas_exact_on_analytic_torus():
    """AD gradient + Hessian of the exact SDF: formulas only, tight tolerance."""
    pts, mean, gauss, principal = on_torus()
    g, h = ops.autodiff_hessian(torus_sdf, pts)
    torch.testing.assert_close(ops.mean_curvature(g, h), mean, atol=1e-10, rtol=0)
    torch.testing.assert_close(ops.gaussian_curvature(g, h), gauss, atol=1e-10, rtol=0)
    torch.testing.assert_close(ops.principal_curvatures(g, h), principal, atol=1e-10, rtol=0)
    pc = ops.principal_curvatures(g, h)
    torch.testing.assert_close(pc.mean(1), ops.mean_curvature(g, h))
    torch.testing.assert_close(pc.prod(1), ops.gaussian_curvature(g, h))
    torch.testing.assert_close(ops.laplacian(h), torch.diagonal(h, dim1=1, dim2=2).sum(1))


@pytest.mark.parametrize("sampler", ["iid", "sobol", "shared"])
def test_sphere_curvature_from_quadratic_fit(sampler):
    r = 0.5
    pts = on_sphere(64, r)
    pts = torch.cat([pts, pts * (1 + 0.02 / r)])  # on the surface and 0.02 outside
    radius = pts.norm(dim=1)  # the level set through each point is a sphere of this radius
    g, h = ops.polyfit_hessian(sphere_sdf(r), pts, sigma=1e-2, k=256, sampler=sampler, seed=0)
    torch.testing.assert_close(ops.mean_curvature(g, h) * radius, torch.ones_like(radius), atol=0.03, rtol=0)
    torch.testing.assert_close(ops.gaussian_curvature(g, h) * radius**2, torch.ones_like(radius), atol=0.06, rtol=0)
    pc = ops.principal_curvatures(g, h)
    assert pc.shape == (128, 2) and torch.all(pc[:, 0] >= pc[:, 1])
    torch.testing.assert_close(pc * radius[:, None], torch.ones_like(pc), atol=0.06, rtol=0)
    normals = ops.normals(g)
    torch.testing.assert_close(normals, pts / radius[:, None], atol=1e-3, rtol=0)
    # the Laplacian of |x| is 2/|x|
    torch.testing.assert_close(ops.laplacian(h) * radius, torch.full_like(radius, 2.0), atol=0.06, rtol=0)


def test_torus_curvature_from_quadratic_fit_and_fd():
    pts, mean, gauss, principal = on_torus()
    for method, kw in [("polyfit", {"sigma": 5e-3, "k": 256, "sampler": "sobol"}), ("fd", {"h": 1e-3})]:
        hm, g = ops.curvature(torus_sdf, pts, "mean", method, **kw)
        torch.testing.assert_close(hm, mean, atol=0.1, rtol=0.02)
        assert (ops.normals(g) - ops.normals(ops.autodiff_gradient(torus_sdf, pts))).norm(dim=1).max() < 2e-3
        kg, _ = ops.curvature(torus_sdf, pts, "gaussian", method, **kw)
        torch.testing.assert_close(kg, gauss, atol=0.3, rtol=0.05)
        pc, _ = ops.curvature(torus_sdf, pts, "principal", method, **kw)
        torch.testing.assert_close(pc, principal, atol=0.1, rtol=0.02)
        lap, _ = ops.curvature(torus_sdf, pts, "laplacian", method, **kw)
        torch.testing.assert_close(lap, 2 * mean, atol=0.2, rtol=0.02)  # |grad| = 1: Laplacian = 2 H
        hess, _ = ops.curvature(torus_sdf, pts, "hessian", method, **kw)
        assert hess.shape == (pts.shape[0], 3, 3)
    # AD is exact on the analytic SDF
    hm, _ = ops.curvature(torus_sdf, pts, "mean", "ad")
    torch.testing.assert_close(hm, mean, atol=1e-10, rtol=0)


def test_circle_curvature_2d():
    r = 0.4
    pts = on_sphere(40, r, m=2)
    g, h = ops.polyfit_hessian(sphere_sdf(r), pts, sigma=1e-2, k=128, sampler="sobol", seed=0)
    torch.testing.assert_close(ops.mean_curvature(g, h) * r, torch.ones(40, dtype=F64), atol=0.02, rtol=0)
    torch.testing.assert_close(ops.gaussian_curvature(g, h), ops.mean_curvature(g, h))
    pc = ops.principal_curvatures(g, h)
    assert pc.shape == (40, 1)
    torch.testing.assert_close(pc[:, 0], ops.mean_curvature(g, h))
    v, _ = ops.curvature(sphere_sdf(r), pts, "mean", "fd", h=1e-3)
    torch.testing.assert_close(v * r, torch.ones(40, dtype=F64), atol=1e-4, rtol=0)


def test_curvature_sign_convention():
    """Convex (SDF negative inside) is positive; flipping the field flips the signs."""
    r = 0.5
    pts = on_sphere(16, r)
    g, h = ops.autodiff_hessian(sphere_sdf(r), pts)
    assert torch.all(ops.mean_curvature(g, h) > 0)
    assert torch.all(ops.mean_curvature(-g, -h) < 0)
    assert torch.all(ops.gaussian_curvature(-g, -h) > 0)  # product of two negatives


def test_curvature_shape_errors():
    with pytest.raises(HnfUsageError, match="expected gradient"):
        ops.mean_curvature(torch.zeros(4, 3), torch.zeros(4, 2, 2))
