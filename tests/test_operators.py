"""Polynomial-fit operators, samplers, the chunked engine, seeding and errors."""

from __future__ import annotations

import itertools

import pytest
import torch

from hnf_cli import operators as ops
from hnf_cli.errors import HnfUsageError
from hnf_cli.operators import engine, polyfit, sampling

F64 = torch.float64


def random_quadratic(m: int, seed: int = 0):
    """f(x) = c + b.x + x^T A x with a symmetric, non-diagonal A; returns (f, grad, hess)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(m, m, generator=g, dtype=F64)
    a = a + a.T
    b = torch.randn(m, generator=g, dtype=F64)
    c = float(torch.randn((), generator=g, dtype=F64))

    def f(x: torch.Tensor) -> torch.Tensor:
        return c + x @ b.to(x) + torch.einsum("ni,ij,nj->n", x, a.to(x), x)

    return f, (lambda x: b.to(x) + 2 * x @ a.to(x)), 2 * a


def smooth(x: torch.Tensor) -> torch.Tensor:
    return torch.sin(2 * x[:, 0]) * torch.cos(x[:, 1]) + torch.exp(0.5 * x[:, -1])


def points(n: int, m: int, seed: int = 1, dtype=F64) -> torch.Tensor:
    return (torch.rand(n, m, generator=torch.Generator().manual_seed(seed), dtype=F64) * 2 - 1).to(dtype)


# ---------------------------------------------------------------- exactness on polynomials


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("sampler", ops.SAMPLERS)
def test_quadratic_fit_exact(m, sampler):
    f, grad, hess = random_quadratic(m, seed=m)
    q = points(40, m)
    g, h = ops.polyfit_hessian(f, q, sigma=0.05, k=64, sampler=sampler, seed=3)
    assert g.dtype == F64 and h.dtype == F64
    assert g.shape == (40, m) and h.shape == (40, m, m)
    torch.testing.assert_close(g, grad(q), atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(h, hess.expand(40, m, m), atol=1e-8, rtol=1e-9)
    # the quadratic fit's gradient through the gradient entry point
    g2 = ops.polyfit_gradient(f, q, sigma=0.05, k=64, sampler=sampler, seed=3, degree=2)
    torch.testing.assert_close(g2, g, atol=0, rtol=0)


@pytest.mark.parametrize("m", [2, 3])
def test_every_hessian_slot(m):
    """A quadratic with one cross term x_i x_j must land in H_ij and H_ji only."""
    q = points(8, m)
    for i, j in itertools.combinations(range(m), 2):

        def f(x, i=i, j=j):
            return 3.0 * x[:, i] * x[:, j]

        _, h = ops.polyfit_hessian(f, q, sigma=0.1, k=32, sampler="sobol", seed=0)
        expected = torch.zeros(m, m, dtype=F64)
        expected[i, j] = expected[j, i] = 3.0
        torch.testing.assert_close(h, expected.expand_as(h), atol=1e-9, rtol=0)
    for i in range(m):
        _, h = ops.polyfit_hessian(lambda x, i=i: x[:, i] ** 2, q, sigma=0.1, k=32, sampler="iid", seed=0)
        expected = torch.zeros(m, m, dtype=F64)
        expected[i, i] = 2.0
        torch.testing.assert_close(h, expected.expand_as(h), atol=1e-9, rtol=0)


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("sampler", ops.SAMPLERS)
def test_linear_fit_exact_on_linear_field(m, sampler):
    b = torch.arange(1, m + 1, dtype=F64)
    q = points(30, m)
    g = ops.polyfit_gradient(lambda x: 0.3 + x @ b, q, sigma=0.02, k=16, sampler=sampler, seed=5)
    torch.testing.assert_close(g, b.expand(30, m), atol=1e-11, rtol=0)


def test_jacobian_of_linear_vector_field():
    w = torch.tensor([[1.0, -2.0, 0.5], [0.0, 3.0, 1.0]], dtype=F64)
    q = points(20, 3)
    jac = ops.polyfit_jacobian(lambda x: x @ w.T + 1.0, q, sigma=0.05, k=32, sampler="iid", seed=0)
    assert jac.shape == (20, 2, 3)
    torch.testing.assert_close(jac, w.expand(20, 2, 3), atol=1e-11, rtol=0)
    # a scalar field is a 1-row Jacobian
    jac1 = ops.polyfit_jacobian(lambda x: x @ w[0], q, sigma=0.05, k=32, seed=0)
    assert jac1.shape == (20, 1, 3)


def test_float32_in_float32_out_and_close_to_float64():
    q64 = points(64, 3)
    g64 = ops.polyfit_gradient(smooth, q64, sigma=0.01, k=128, sampler="sobol", seed=2)
    g32 = ops.polyfit_gradient(smooth, q64.float(), sigma=0.01, k=128, sampler="sobol", seed=2)
    assert g32.dtype == torch.float32
    # same offsets (drawn in float64); float32 field values differ by ~1e-7 / sigma
    torch.testing.assert_close(g32.double(), g64, atol=2e-3, rtol=0)


def test_smooth_field_gradient_accuracy():
    q = points(64, 3)
    x = q.clone().requires_grad_(True)
    (exact,) = torch.autograd.grad(smooth(x).sum(), x)
    for sampler in ops.SAMPLERS:
        for degree in (1, 2):
            g = ops.polyfit_gradient(smooth, q, sigma=1e-3, k=64, sampler=sampler, seed=0, degree=degree)
            # linear fit: curvature leaks in through the samples' random moments,
            # O(sigma |H| / sqrt(k)); quadratic fit: O(sigma^2 |D^3 f|)
            assert (g - exact).norm(dim=1).max() < (5e-3 if degree == 1 else 1e-4)


def test_no_graph_by_default():
    theta = torch.tensor([1.0, 2.0, 3.0], dtype=F64, requires_grad=True)
    g = ops.polyfit_gradient(lambda x: x @ theta, points(5, 3), sigma=0.1, k=16, seed=0)
    assert not g.requires_grad
    g = ops.polyfit_gradient(lambda x: x @ theta, points(5, 3), sigma=0.1, k=16, seed=0, differentiable=True)
    assert g.requires_grad


def test_field_returning_n_by_1():
    f, grad, _ = random_quadratic(3)
    q = points(10, 3)
    a = ops.polyfit_gradient(lambda x: f(x)[:, None], q, sigma=0.1, k=32, seed=0, degree=2)
    torch.testing.assert_close(a, grad(q), atol=1e-10, rtol=0)


def test_shared_operator_is_pseudo_inverse():
    st = sampling.shared_stencil(64, 3, seed=0)
    for degree in (1, 2):
        p = polyfit.shared_operator(st, degree)
        b = polyfit.design_matrix(st, degree)
        assert p.shape == (polyfit.n_coefficients(3, degree), 64)
        torch.testing.assert_close(p @ b, torch.eye(p.shape[0], dtype=F64), atol=1e-12, rtol=0)


def test_solver_matches_lstsq():
    u = torch.randn(50, 40, 3, dtype=F64)
    y = torch.randn(50, 40, 2, dtype=F64)
    b = polyfit.design_matrix(u, 2)
    torch.testing.assert_close(polyfit.solve_least_squares(b, y), torch.linalg.lstsq(b, y).solution)


def test_solver_falls_back_on_degenerate_rows():
    u = torch.randn(3, 20, 2, dtype=F64)
    u[1] = 0.0  # all samples at the centre: singular Gram matrix
    y = torch.randn(3, 20, 1, dtype=F64)
    coef = polyfit.solve_least_squares(polyfit.design_matrix(u, 1), y)
    assert torch.isfinite(coef).all()


# ---------------------------------------------------------------- samplers


@pytest.mark.parametrize("name", ops.SAMPLERS)
def test_sampler_shapes_and_moments(name):
    z = sampling.offsets(name, 64, 256, 3, seed=0)
    assert z.shape == (64, 256, 3) and z.dtype == F64
    assert abs(z.mean().item()) < 0.05
    assert abs(z.var().item() - 1.0) < 0.05


def test_sobol_rows_differ_and_are_stratified():
    z = sampling.sobol(4, 256, 3, seed=0)
    assert not torch.equal(z[0], z[1])
    u = torch.special.ndtr(z)  # back to uniforms: each run of 256 is a net
    for row in u:
        counts = torch.histc(row[:, 0], bins=16, min=0, max=1)
        assert torch.all(counts == 16)


def test_shared_is_one_stencil():
    z = sampling.shared(10, 32, 2, seed=4)
    assert torch.equal(z[0], z[9])
    torch.testing.assert_close(z[0], sampling.shared_stencil(32, 2, seed=4))


def test_sampler_ranges_are_consistent():
    for name in ("iid", "sobol"):
        smp = sampling.make_sampler(name, 300, 3, seed=7)  # block of 873 queries
        full = smp(0, 2000)
        again = sampling.make_sampler(name, 300, 3, seed=7)
        torch.testing.assert_close(again(850, 1800), full[850:1800], atol=0, rtol=0)
        torch.testing.assert_close(again(5, 6), full[5:6], atol=0, rtol=0)


def test_unknown_sampler():
    with pytest.raises(HnfUsageError, match="unknown sampler 'halton'.*iid, sobol, shared"):
        sampling.make_sampler("halton", 8, 3, seed=0)
    with pytest.raises(HnfUsageError, match="unknown sampler"):
        ops.polyfit_gradient(smooth, points(4, 3), sigma=0.1, sampler="grid")


def test_seed_and_generator():
    assert sampling.resolve_seed(5) == 5
    assert sampling.resolve_seed(-1) == 2**63 - 1
    with pytest.raises(HnfUsageError, match="seed must be an integer"):
        sampling.resolve_seed(1.5)
    a = sampling.resolve_seed(generator=torch.Generator().manual_seed(1))
    b = sampling.resolve_seed(generator=torch.Generator().manual_seed(1))
    assert a == b
    torch.manual_seed(123)
    c = sampling.resolve_seed()
    torch.manual_seed(123)
    assert sampling.resolve_seed() == c
    with pytest.raises(HnfUsageError, match="either seed or generator"):
        sampling.resolve_seed(1, torch.Generator())
    assert sampling.mix_seed(0, 0) != sampling.mix_seed(0, 1) != sampling.mix_seed(1, 0)
    assert 0 <= sampling.mix_seed(2**70, -3) < 2**63


# ---------------------------------------------------------------- seeding and chunking


@pytest.mark.parametrize("sampler", ops.SAMPLERS)
def test_fixed_seed_reproduces_and_seeds_differ(sampler):
    q = points(100, 3)
    a = ops.polyfit_hessian(smooth, q, sigma=0.05, k=32, sampler=sampler, seed=11)
    b = ops.polyfit_hessian(smooth, q, sigma=0.05, k=32, sampler=sampler, seed=11)
    c = ops.polyfit_hessian(smooth, q, sigma=0.05, k=32, sampler=sampler, seed=12)
    assert torch.equal(a.gradient, b.gradient) and torch.equal(a.hessian, b.hessian)
    assert not torch.equal(a.gradient, c.gradient)
    g1 = ops.polyfit_gradient(smooth, q, sigma=0.05, k=32, sampler=sampler, generator=torch.Generator().manual_seed(3))
    g2 = ops.polyfit_gradient(smooth, q, sigma=0.05, k=32, sampler=sampler, generator=torch.Generator().manual_seed(3))
    assert torch.equal(g1, g2)


@pytest.mark.parametrize("sampler", ops.SAMPLERS)
def test_chunked_equals_unchunked(sampler, monkeypatch):
    monkeypatch.setattr(sampling, "SAMPLES_PER_BLOCK", 2**12)  # k=32: seed blocks of 128 queries
    q = points(700, 3, dtype=torch.float32)
    kw = dict(sigma=0.02, k=32, sampler=sampler, seed=0)
    full = ops.polyfit_hessian(smooth, q, **kw)
    for chunk in (97, 128, 300):
        part = ops.polyfit_hessian(smooth, q, chunk=chunk, **kw)
        assert torch.equal(part.gradient, full.gradient)
        assert torch.equal(part.hessian, full.hessian)
    one_by_one = ops.polyfit_hessian(smooth, q[120:140], chunk=1, **kw)  # global indices 0..19 now
    assert torch.equal(one_by_one.hessian, ops.polyfit_hessian(smooth, q[120:140], **kw).hessian)
    small = ops.polyfit_gradient(smooth, q, max_memory_mb=5, **kw)
    assert torch.equal(small, ops.polyfit_gradient(smooth, q, **kw))


def test_chunked_equals_unchunked_default_blocks():
    q = points(1100, 3)
    kw = dict(sigma=0.02, k=256, sampler="iid", seed=0)  # blocks of 1024 queries
    assert torch.equal(ops.polyfit_gradient(smooth, q, **kw), ops.polyfit_gradient(smooth, q, chunk=333, **kw))


def test_dispatchers_chunk_independent():
    q = points(700, 3)
    for method, kw in [
        ("polyfit", dict(sigma=0.03, sampler="iid")),
        ("gad", dict(sigma=0.03, k=16)),
        ("sfd", dict(h=0.01, samples=8)),
        ("fd", dict(h=0.01)),
        ("ad", {}),
    ]:
        a = ops.gradient(smooth, q, method, seed=4, **kw)
        b = ops.gradient(smooth, q, method, seed=4, chunk=97, **kw)
        assert torch.equal(a, b), method
    for method, kw in [("polyfit", dict(sigma=0.03, k=64, sampler="sobol")), ("fd", dict(h=0.01))]:
        v1, g1 = ops.curvature(smooth, q, "mean", method, seed=1, **kw)
        v2, g2 = ops.curvature(smooth, q, "mean", method, seed=1, chunk=50, **kw)
        assert torch.equal(v1, v2) and torch.equal(g1, g2), method


def test_progress_reports_cumulative_counts():
    seen: list[int] = []
    ops.polyfit_gradient(smooth, points(1000, 3), sigma=0.05, k=16, seed=0, chunk=300, progress=seen.append)
    assert seen == [300, 600, 900, 1000]


def test_engine_preallocates_and_handles_tuples_and_empty():
    q = points(10, 2)
    calls = []

    def fn(x, start):
        calls.append((start, x.shape[0]))
        return x.sum(1), x * 2

    s, d = engine.run_chunked(fn, q, chunk=4)
    assert calls == [(0, 4), (4, 4), (8, 2)]
    torch.testing.assert_close(s, q.sum(1))
    torch.testing.assert_close(d, q * 2)
    out = engine.run_chunked(lambda x, start: x[:, 0], q[:0])
    assert out.shape == (0,)
    g = ops.polyfit_gradient(smooth, points(0, 3), sigma=0.1, k=8, seed=0)
    assert g.shape == (0, 3)


def test_chunk_size_from_budget():
    assert engine.chunk_size(10**7, 3, chunk=500) == 500
    assert engine.chunk_size(100, 3, chunk=500) == 100
    size = engine.chunk_size(10**7, 3, samples_per_point=256, align=1024, max_memory_mb=2048)
    assert size % 1024 == 0 and 0 < size < 10**7
    assert engine.chunk_size(10**7, 3, samples_per_point=256) < 1024  # default 512 MiB
    with pytest.raises(HnfUsageError, match="chunk"):
        engine.chunk_size(10, 3, chunk=0)
    with pytest.raises(HnfUsageError, match="max_memory_mb"):
        engine.chunk_size(10, 3, max_memory_mb=-1)


# ---------------------------------------------------------------- errors


def test_k_too_small():
    q = points(4, 3)
    with pytest.raises(HnfUsageError, match=r"k=4 .*linear fit in 3D.*exceed the 4 coefficients"):
        ops.polyfit_gradient(smooth, q, sigma=0.1, k=4)
    ops.polyfit_gradient(smooth, q, sigma=0.1, k=5)
    with pytest.raises(HnfUsageError, match=r"k=10 .*quadratic fit in 3D.*exceed the 10 coefficients"):
        ops.polyfit_hessian(smooth, q, sigma=0.1, k=10)
    with pytest.raises(HnfUsageError, match="exceed the 6 coefficients"):
        ops.polyfit_hessian(smooth, points(4, 2), sigma=0.1, k=6)
    with pytest.raises(HnfUsageError, match="exceed the 10"):
        ops.curvature(smooth, q, "mean", "polyfit", sigma=0.1, k=8)


@pytest.mark.parametrize("sigma", [0.0, -0.1, float("nan"), float("inf")])
def test_bad_sigma(sigma):
    with pytest.raises(HnfUsageError, match="sigma must be a finite number > 0"):
        ops.polyfit_gradient(smooth, points(4, 3), sigma=sigma)
    with pytest.raises(HnfUsageError, match="sigma"):
        ops.gradient(smooth, points(4, 3), "gad", sigma=sigma)


def test_bad_degree_points_and_field():
    with pytest.raises(HnfUsageError, match="degree"):
        ops.polyfit_gradient(smooth, points(4, 3), sigma=0.1, degree=3)
    with pytest.raises(HnfUsageError, match=r"points must have shape \(N, m\)"):
        ops.polyfit_gradient(smooth, torch.zeros(3), sigma=0.1)
    with pytest.raises(HnfUsageError, match="floating point"):
        ops.polyfit_gradient(smooth, torch.zeros(3, 3, dtype=torch.long), sigma=0.1)
    with pytest.raises(HnfUsageError, match="scalar field"):
        ops.polyfit_gradient(lambda x: x, points(4, 3), sigma=0.1, k=8)
    with pytest.raises(HnfUsageError, match="the field returned shape"):
        ops.polyfit_gradient(lambda x: x.sum(), points(4, 3), sigma=0.1, k=8)


def test_dispatcher_errors():
    q = points(4, 3)
    with pytest.raises(
        HnfUsageError, match="unknown gradient method 'sobel'; choose one of: ad, fd, gad, native, polyfit, sfd"
    ):
        ops.gradient(smooth, q, "sobel")
    with pytest.raises(HnfUsageError, match="method 'polyfit' needs sigma"):
        ops.gradient(smooth, q, "polyfit")
    with pytest.raises(HnfUsageError, match="method 'fd' needs h"):
        ops.gradient(smooth, q, "fd")
    with pytest.raises(HnfUsageError, match="method 'sfd' needs h"):
        ops.gradient(smooth, q, "sfd")
    with pytest.raises(HnfUsageError, match="unknown sampler"):
        ops.gradient(smooth, q, "polyfit", sigma=0.1, sampler="nope")
    with pytest.raises(HnfUsageError, match="unknown curvature quantity 'median'"):
        ops.curvature(smooth, q, "median")
    with pytest.raises(HnfUsageError, match="unknown curvature method 'gad'"):
        ops.curvature(smooth, q, "mean", "gad")
    with pytest.raises(HnfUsageError, match="method 'fd' needs h"):
        ops.curvature(smooth, q, "mean", "fd")
    assert ops.GRADIENT_METHODS == {"ad", "fd", "gad", "sfd", "polyfit", "native"}


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_device_and_dtype():
    f, grad, hess = random_quadratic(3)
    q = points(300, 3).cuda()
    for sampler in ops.SAMPLERS:
        g, h = ops.polyfit_hessian(f, q, sigma=0.05, k=64, sampler=sampler, seed=0)
        assert g.device.type == "cuda" and g.dtype == F64
        torch.testing.assert_close(g, grad(q), atol=1e-9, rtol=0)
        torch.testing.assert_close(h, hess.cuda().expand(300, 3, 3), atol=1e-7, rtol=0)
        a = ops.polyfit_gradient(smooth, q.float(), sigma=0.02, k=256, sampler=sampler, seed=0)
        b = ops.polyfit_gradient(smooth, q.float(), sigma=0.02, k=256, sampler=sampler, seed=0, chunk=77)
        assert torch.equal(a, b)
    for method, kw in [("ad", {}), ("fd", dict(h=1e-3)), ("gad", dict(sigma=1e-3, k=16)), ("sfd", dict(h=1e-3))]:
        assert ops.gradient(smooth, q, method, **kw).device.type == "cuda"
    v, _ = ops.curvature(smooth, q, "principal", "polyfit", sigma=0.05, k=64)
    assert v.device.type == "cuda" and v.shape == (300, 2)
