"""Property tests (hypothesis) and gradcheck of the polynomial-fit operators."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from hnf_cli import operators as ops
from hnf_cli.operators import sampling

F64 = torch.float64
SETTINGS = settings(max_examples=20, deadline=None)


def quadratic_from_seed(m: int, seed: int, scale: float):
    gen = torch.Generator().manual_seed(seed)
    a = scale * torch.randn(m, m, generator=gen, dtype=F64)
    a = a + a.T
    b = scale * torch.randn(m, generator=gen, dtype=F64)
    c = float(torch.randn((), generator=gen, dtype=F64))

    def f(x):
        return c + x @ b + torch.einsum("ni,ij,nj->n", x, a, x)

    return f, b, a


def rotation(m: int, seed: int) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(m, m, generator=torch.Generator().manual_seed(seed), dtype=F64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def wiggly(x: torch.Tensor) -> torch.Tensor:
    return torch.sin(3 * x[:, 0] + x[:, 1]) + torch.cos(2 * x[:, -1]) * x[:, 0] + 0.3 * (x**2).sum(1)


@SETTINGS
@given(
    m=st.sampled_from([2, 3]),
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(0.01, 10.0),
    sigma=st.floats(1e-3, 0.3),
    sampler=st.sampled_from(ops.SAMPLERS),
)
def test_any_quadratic_is_fitted_exactly(m, seed, scale, sigma, sampler):
    f, b, a = quadratic_from_seed(m, seed, scale)
    q = torch.rand(6, m, generator=torch.Generator().manual_seed(seed + 1), dtype=F64) * 2 - 1
    g, h = ops.polyfit_hessian(f, q, sigma=sigma, k=48, sampler=sampler, seed=seed)
    tol = 1e-9 * (1 + scale)
    torch.testing.assert_close(g, b + 2 * q @ a, atol=tol, rtol=1e-9)
    torch.testing.assert_close(h, (2 * a).expand_as(h), atol=tol / sigma, rtol=1e-8)


@SETTINGS
@given(m=st.sampled_from([2, 3]), seed=st.integers(0, 2**31 - 1), sigma=st.floats(1e-3, 0.2))
def test_rotating_points_and_field_rotates_derivatives(m, seed, sigma):
    """f_R(x) = f(R^T x) sampled on the rotated stencil: grad_R = R grad, H_R = R H R^T."""
    rot = rotation(m, seed)
    stencil = sampling.shared_stencil(32, m, seed=seed)
    q = torch.rand(5, m, generator=torch.Generator().manual_seed(seed), dtype=F64) * 2 - 1
    g, h = ops.polyfit_hessian(wiggly, q, sigma=sigma, stencil=stencil)
    g_r, h_r = ops.polyfit_hessian(lambda x: wiggly(x @ rot), q @ rot.T, sigma=sigma, stencil=stencil @ rot.T)
    torch.testing.assert_close(g_r, g @ rot.T, atol=1e-8, rtol=1e-8)
    torch.testing.assert_close(h_r, rot @ h @ rot.T, atol=1e-6 / sigma, rtol=1e-7)
    # and, with independent samples, within the operator's own accuracy
    g1 = ops.polyfit_gradient(wiggly, q, sigma=1e-3, k=64, sampler="sobol", seed=seed, degree=2)
    g2 = ops.polyfit_gradient(
        lambda x: wiggly(x @ rot), q @ rot.T, sigma=1e-3, k=64, sampler="sobol", seed=seed, degree=2
    )
    torch.testing.assert_close(g2, g1 @ rot.T, atol=1e-4, rtol=0)


@SETTINGS
@given(
    m=st.sampled_from([2, 3]),
    seed=st.integers(0, 2**31 - 1),
    s1=st.floats(1e-3, 0.5),
    s2=st.floats(1e-3, 0.5),
    sampler=st.sampled_from(ops.SAMPLERS),
)
def test_sigma_does_not_matter_on_a_quadratic(m, seed, s1, s2, sampler):
    f, _, _ = quadratic_from_seed(m, seed, 1.0)
    q = torch.rand(4, m, generator=torch.Generator().manual_seed(seed), dtype=F64) * 2 - 1
    a = ops.polyfit_hessian(f, q, sigma=s1, k=32, sampler=sampler, seed=seed)
    b = ops.polyfit_hessian(f, q, sigma=s2, k=32, sampler=sampler, seed=seed)
    torch.testing.assert_close(a.gradient, b.gradient, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(a.hessian, b.hessian, atol=1e-7 / min(s1, s2), rtol=1e-8)


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), m=st.sampled_from([2, 3]))
def test_curvatures_are_rotation_invariant(seed, m):
    gen = torch.Generator().manual_seed(seed)
    g = torch.randn(8, m, generator=gen, dtype=F64)
    h = torch.randn(8, m, m, generator=gen, dtype=F64)
    h = h + h.transpose(1, 2)
    rot = rotation(m, seed)
    g_r, h_r = g @ rot.T, rot @ h @ rot.T
    for fn in (ops.mean_curvature, ops.gaussian_curvature, ops.principal_curvatures):
        torch.testing.assert_close(fn(g_r, h_r), fn(g, h), atol=1e-9, rtol=1e-9)
    pc = ops.principal_curvatures(g, h)
    torch.testing.assert_close(pc.mean(1), ops.mean_curvature(g, h))
    torch.testing.assert_close(pc.prod(1), ops.gaussian_curvature(g, h))


def _param_field(theta: torch.Tensor):
    def f(x):
        feats = torch.stack(
            [torch.sin(x[:, 0]), torch.cos(2 * x[:, 1]), x[:, 0] * x[:, 2], torch.exp(0.3 * x[:, 1])], 1
        )
        return feats @ theta

    return f


def test_gradcheck_polyfit_wrt_field_parameters():
    q = torch.rand(6, 3, generator=torch.Generator().manual_seed(0), dtype=F64) * 2 - 1
    theta = torch.tensor([0.5, -1.0, 2.0, 0.3], dtype=F64, requires_grad=True)

    def grad_of(t):
        return ops.polyfit_gradient(_param_field(t), q, sigma=0.05, k=16, sampler="shared", seed=0, differentiable=True)

    def hess_of(t):
        return ops.polyfit_hessian(
            _param_field(t), q, sigma=0.05, k=16, sampler="shared", seed=0, differentiable=True
        ).hessian

    assert torch.autograd.gradcheck(grad_of, (theta,))
    assert torch.autograd.gradcheck(hess_of, (theta,))

    def grad_iid_chunked(t):
        return ops.polyfit_gradient(
            _param_field(t), q, sigma=0.05, k=16, sampler="iid", seed=0, differentiable=True, chunk=4
        )

    assert torch.autograd.gradcheck(grad_iid_chunked, (theta,))


# --------------------------------------------------------------------------------------------
# The paths the CLI takes: the linear fit (the default for normals), the dispatchers, chunking.


@SETTINGS
@given(
    m=st.sampled_from([2, 3]),
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(0.01, 10.0),
    sigma=st.floats(1e-3, 0.3),
    sampler=st.sampled_from(ops.SAMPLERS),
)
def test_any_affine_function_is_fitted_exactly_by_the_linear_fit(m, seed, scale, sigma, sampler):
    gen = torch.Generator().manual_seed(seed)
    b = scale * torch.randn(m, generator=gen, dtype=F64)
    c = float(torch.randn((), generator=gen, dtype=F64))
    q = torch.rand(5, m, generator=gen, dtype=F64) * 2 - 1
    g = ops.polyfit_gradient(lambda x: c + x @ b, q, sigma=sigma, k=24, sampler=sampler, seed=seed, degree=1)
    torch.testing.assert_close(g, b.expand_as(g), atol=1e-9 * (1 + scale), rtol=1e-9)


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    sigma=st.floats(1e-3, 0.3),
    sampler=st.sampled_from(ops.SAMPLERS),
)
def test_dispatchers_fit_any_quadratic_exactly(seed, sigma, sampler):
    """`gradient(..., "polyfit", degree=2)` and `curvature(..., "mean" / "hessian")`, the calls
    behind `hnf normals --degree 2` and `hnf curvature`, are exact on a quadratic."""
    f, b, a = quadratic_from_seed(3, seed, 1.0)
    q = torch.rand(6, 3, generator=torch.Generator().manual_seed(seed + 2), dtype=F64) * 2 - 1
    exact_g, exact_h = b + 2 * q @ a, (2 * a).expand(6, 3, 3)
    g = ops.gradient(f, q, "polyfit", sigma=sigma, k=32, sampler=sampler, seed=seed, degree=2)
    torch.testing.assert_close(g, exact_g, atol=1e-9, rtol=1e-9)
    hess, g2 = ops.curvature(f, q, "hessian", "polyfit", sigma=sigma, k=32, sampler=sampler, seed=seed)
    torch.testing.assert_close(hess, exact_h, atol=1e-7 / sigma, rtol=1e-7)
    torch.testing.assert_close(g2, exact_g, atol=1e-9, rtol=1e-9)
    mean, _ = ops.curvature(f, q, "mean", "polyfit", sigma=sigma, k=32, sampler=sampler, seed=seed)
    torch.testing.assert_close(mean, ops.mean_curvature(exact_g, exact_h), atol=1e-6 / sigma, rtol=1e-6)


@SETTINGS
@given(m=st.sampled_from([2, 3]), seed=st.integers(0, 2**31 - 1), sigma=st.floats(1e-3, 0.2))
def test_rotation_rotates_the_linear_fit_gradient(m, seed, sigma):
    """The default normals operator (linear fit): with the stencil rotated with the points and
    the field, the gradient rotates exactly, for any field."""
    rot = rotation(m, seed)
    stencil = sampling.shared_stencil(24, m, seed=seed)
    q = torch.rand(5, m, generator=torch.Generator().manual_seed(seed), dtype=F64) * 2 - 1
    g = ops.polyfit_gradient(wiggly, q, sigma=sigma, stencil=stencil, degree=1)
    g_r = ops.polyfit_gradient(lambda x: wiggly(x @ rot), q @ rot.T, sigma=sigma, stencil=stencil @ rot.T, degree=1)
    torch.testing.assert_close(g_r, g @ rot.T, atol=1e-8, rtol=1e-8)


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    s1=st.floats(1e-3, 0.5),
    s2=st.floats(1e-3, 0.5),
    sampler=st.sampled_from(ops.SAMPLERS),
)
def test_sigma_does_not_change_the_quadratic_normals_fit(seed, s1, s2, sampler):
    f, _, _ = quadratic_from_seed(3, seed, 1.0)
    q = torch.rand(4, 3, generator=torch.Generator().manual_seed(seed), dtype=F64) * 2 - 1
    a = ops.polyfit_gradient(f, q, sigma=s1, k=32, sampler=sampler, seed=seed, degree=2)
    b = ops.polyfit_gradient(f, q, sigma=s2, k=32, sampler=sampler, seed=seed, degree=2)
    torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    chunk=st.integers(1, 40),
    sampler=st.sampled_from(ops.SAMPLERS),
    method=st.sampled_from(["polyfit", "gad", "sfd"]),
)
def test_chunk_size_never_changes_a_stochastic_result(seed, chunk, sampler, method):
    """Random samples are drawn per query index, so any chunking gives the same answer."""
    q = torch.rand(37, 3, generator=torch.Generator().manual_seed(seed), dtype=F64) * 2 - 1
    opts = dict(sigma=0.05, h=0.05, k=16, sampler=sampler, seed=seed, samples=4)
    whole = ops.gradient(wiggly, q, method, **opts)
    parts = ops.gradient(wiggly, q, method, chunk=chunk, **opts)
    torch.testing.assert_close(parts, whole, atol=1e-12, rtol=1e-12)
