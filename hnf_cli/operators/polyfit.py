"""Local polynomial-fitting operators (paper section 3.2).

Around each query ``q`` the field is sampled at ``x_j = q + sigma * z_j`` (``z`` from a
sampler of :mod:`hnf_cli.operators.sampling`) and a polynomial is fitted by least
squares in the centred, sigma-scaled coordinates ``u = (x - q) / sigma``:

* linear (``degree=1``): monomials ``[1, u_1 .. u_m]`` (``m + 1`` coefficients);
* quadratic (``degree=2``): ``[1, u_1 .. u_m, u_i u_j (i < j, lexicographic),
  u_1^2 .. u_m^2]`` (``(m + 1)(m + 2) / 2`` coefficients).

Then ``gradient_i = c_{u_i} / sigma``, ``H_ij = c_{u_i u_j} / sigma^2`` (``i != j``, each
cross coefficient written to its own pair of slots) and ``H_ii = 2 c_{u_i^2} / sigma^2``.
The fit is solved per query in float64 from the normal equations with a Cholesky
factorisation (the scaled design is well conditioned: cond(B^T B) ~ 10 - 100); queries
whose factorisation fails fall back to ``torch.linalg.lstsq``.  With the ``shared``
sampler the least-squares operator is one fixed ``(n_coeffs, k)`` pseudo-inverse, and
the fit is a matrix product.

Units: ``points`` and ``sigma`` in field coordinates; gradients in field units per
length, Hessians per length squared.  Outputs keep the dtype of ``points``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.methods import check_fit_k, fit_samples
from hnf_cli.operators.engine import check_points, run_chunked
from hnf_cli.operators.sampling import OffsetSampler, make_sampler

Field = Callable[[torch.Tensor], torch.Tensor]
Progress = Callable[[int], object]


class Derivatives(NamedTuple):
    """Gradient ``(N, m)`` and Hessian ``(N, m, m)`` (None for a linear fit)."""

    gradient: torch.Tensor
    hessian: torch.Tensor | None


def n_coefficients(m: int, degree: int) -> int:
    """Number of monomials of the fit: ``m + 1`` (linear) or ``(m+1)(m+2)/2``."""
    return m + 1 if degree == 1 else (m + 1) * (m + 2) // 2


def check_sigma(sigma: float | None, name: str = "sigma") -> float:
    """Return ``sigma`` as a float if it is finite and > 0, else raise HnfUsageError."""
    if sigma is None:
        raise HnfUsageError(f"{name} is required for this operator")
    try:
        value = float(sigma)
    except (TypeError, ValueError):
        raise HnfUsageError(f"{name} must be a number, got {sigma!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise HnfUsageError(f"{name} must be a finite number > 0, got {sigma!r}")
    return value


def _check_fit_args(degree: int, k: int, m: int) -> None:
    if degree not in (1, 2):
        raise HnfUsageError(f"degree must be 1 (linear) or 2 (quadratic), got {degree!r}")
    check_fit_k(k, degree, m)


def _pairs(m: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    iu = torch.triu_indices(m, m, offset=1, device=device)
    return iu[0], iu[1]


def design_matrix(u: torch.Tensor, degree: int) -> torch.Tensor:
    """Monomials of the fit evaluated at scaled offsets.

    Parameters
    ----------
    u
        ``(..., k, m)`` scaled offsets ``(x - q) / sigma``.
    degree
        1 or 2.

    Returns
    -------
    torch.Tensor
        ``(..., k, p)``: columns ``1, u_i``, then (degree 2) ``u_i u_j`` for
        ``i < j`` in lexicographic order, then ``u_i^2``.
    """
    m = u.shape[-1]
    out = u.new_empty((*u.shape[:-1], n_coefficients(m, degree)))
    out[..., 0] = 1.0
    out[..., 1 : 1 + m] = u
    if degree == 2:
        col = 1 + m
        for i in range(m):
            for j in range(i + 1, m):
                out[..., col] = u[..., i] * u[..., j]
                col += 1
        out[..., col:] = u * u
    return out


def solve_least_squares(design: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    """Batched least squares ``argmin_c |B c - y|`` in float64.

    Parameters
    ----------
    design
        ``(n, k, p)`` design matrices.
    values
        ``(n, k, r)`` right-hand sides.

    Returns
    -------
    torch.Tensor
        ``(n, p, r)`` coefficients (float64).  Normal equations + Cholesky; rows
        whose Gram matrix is not positive definite are re-solved with lstsq.
    """
    b = design.to(torch.float64)
    y = values.to(torch.float64)
    bt = b.transpose(-1, -2)
    gram = bt @ b
    rhs = bt @ y
    chol, info = torch.linalg.cholesky_ex(gram)
    coef = torch.cholesky_solve(rhs, chol)
    bad = info != 0
    if bool(bad.any()):
        coef[bad] = torch.linalg.lstsq(b[bad].cpu(), y[bad].cpu()).solution.to(coef)
    return coef


def shared_operator(stencil: torch.Tensor, degree: int) -> torch.Tensor:
    """The fixed least-squares operator of a shared stencil.

    Parameters
    ----------
    stencil
        ``(k, m)`` scaled offsets.
    degree
        1 or 2.

    Returns
    -------
    torch.Tensor
        ``(p, k)`` float64 pseudo-inverse of the stencil's design matrix: the
        coefficients of a query are ``P @ y``.
    """
    b = design_matrix(stencil.to(torch.float64), degree)
    return torch.linalg.pinv(b)


def _field_values(field: Field, x: torch.Tensor, n: int, k: int) -> torch.Tensor:
    """Evaluate the field on ``(n * k, m)`` points -> ``(n, k, r)``."""
    y = field(x)
    if not isinstance(y, torch.Tensor):
        raise HnfUsageError(f"the field must return a torch.Tensor, got {type(y).__name__}")
    if y.ndim == 0 or y.ndim > 2 or y.shape[0] != x.shape[0]:
        raise HnfUsageError(
            f"the field returned shape {tuple(y.shape)} for {x.shape[0]} points; expected (N,), (N, 1) or (N, n)"
        )
    return y.reshape(n, k, y.shape[1] if y.ndim == 2 else 1)


def _fit_kernel(
    field: Field,
    sampler: OffsetSampler,
    sigma: float,
    degree: int,
    stencil_op: torch.Tensor | None,
    stencil: torch.Tensor | None,
) -> Callable[[torch.Tensor, int], torch.Tensor]:
    """Kernel ``(q (n, m), start) -> coefficients (n, p, r)`` in u-coordinates (float64)."""

    def kernel(q: torch.Tensor, start: int) -> torch.Tensor:
        n, m = q.shape
        k = sampler.k
        q64 = q.detach().to(torch.float64)
        if stencil is not None:
            z = stencil.unsqueeze(0).expand(n, k, m)
        else:
            z = sampler(start, start + n)
        x = (q64.unsqueeze(1) + sigma * z).to(q.dtype)
        y = _field_values(field, x.reshape(n * k, m), n, k).to(torch.float64)
        y = y - y.mean(dim=1, keepdim=True)  # the constant column absorbs it
        if stencil_op is not None:
            return torch.einsum("pk,nkr->npr", stencil_op, y)
        u = (x.to(torch.float64) - q64.unsqueeze(1)) / sigma
        return solve_least_squares(design_matrix(u, degree), y)

    return kernel


def fit_chunked(
    field: Field,
    points: torch.Tensor,
    *,
    sigma: float,
    k: int | None,
    sampler: str | None,
    seed: int | None,
    generator: torch.Generator | None,
    degree: int,
    stencil: torch.Tensor | None,
    chunk: int | None,
    max_memory_mb: float | None,
    progress: Progress | None,
    differentiable: bool,
    post: Callable[[torch.Tensor], torch.Tensor | tuple[torch.Tensor, ...]],
    first_index: int = 0,
) -> torch.Tensor | tuple[torch.Tensor, ...]:
    """Chunked polynomial fit; ``post`` maps each chunk's ``(n, p, r)`` float64
    coefficients (u-coordinates) to the chunk's outputs (used by the public fits and
    by the curvature dispatcher, which reduces each chunk to the requested quantity).
    ``first_index``: global index of ``points[0]`` (see :class:`OffsetSampler`).
    """
    check_points(points)
    sigma = check_sigma(sigma)
    if degree in (1, 2):
        sampler, k = fit_samples("linear" if degree == 1 else "quadratic", sampler, k)
    m = points.shape[1]
    if stencil is not None:
        if stencil.ndim != 2 or stencil.shape[1] != m:
            raise HnfUsageError(f"stencil must have shape (k, {m}), got {tuple(stencil.shape)}")
        stencil = stencil.detach().to(device=points.device, dtype=torch.float64)
        k = stencil.shape[0]
    _check_fit_args(degree, k, m)
    smp = make_sampler(sampler, int(k), m, seed=seed, generator=generator, device=points.device,
                       first_index=first_index)
    op = None
    if stencil is not None:
        op = shared_operator(stencil, degree)
    elif smp.name == "shared":
        op = shared_operator(smp.stencil, degree)
    kernel = _fit_kernel(field, smp, sigma, degree, op, stencil)

    def run(q: torch.Tensor, start: int):
        with torch.set_grad_enabled(differentiable and torch.is_grad_enabled()):
            return post(kernel(q, start))

    p = n_coefficients(m, degree)
    return run_chunked(
        run,
        points,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        samples_per_point=int(k),
        bytes_per_sample=4096 + 8 * (p + 2 * m),
        align=smp.block,
        progress=progress,
    )


def gradient_from_coefficients(coef: torch.Tensor, m: int, sigma: float) -> torch.Tensor:
    """``(n, p, r)`` coefficients -> ``(n, r, m)`` Jacobian."""
    return coef[:, 1 : 1 + m, :].transpose(1, 2) / sigma


def hessian_from_coefficients(coef: torch.Tensor, m: int, sigma: float) -> torch.Tensor:
    """``(n, p, 1)`` quadratic coefficients -> ``(n, m, m)`` Hessian."""
    n = coef.shape[0]
    c = coef[..., 0]
    npairs = m * (m - 1) // 2
    cross = c[:, 1 + m : 1 + m + npairs]
    square = c[:, 1 + m + npairs :]
    i, j = _pairs(m, coef.device)
    hess = coef.new_zeros((n, m, m))
    hess[:, i, j] = cross
    hess[:, j, i] = cross
    idx = torch.arange(m, device=coef.device)
    hess[:, idx, idx] = 2.0 * square
    return hess / sigma**2


def polyfit_jacobian(
    field: Field,
    points: torch.Tensor,
    *,
    sigma: float,
    k: int | None = None,
    sampler: str | None = None,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    degree: int = 1,
    stencil: torch.Tensor | None = None,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
    differentiable: bool = False,
) -> torch.Tensor:
    """Jacobian of a vector field from a local polynomial fit.

    Parameters
    ----------
    field
        Callable ``(M, m) -> (M, n)`` (or ``(M,)``, treated as ``n = 1``).
    points
        ``(N, m)`` query points.
    sigma
        Standard deviation of the sample offsets (length units, > 0).
    k
        Samples per query; must exceed the number of fit coefficients. None: the default of
        the fit's degree (:data:`~hnf_cli.methods.FIT_SAMPLES`: 128 linear, 256 quadratic).
    sampler
        One of :data:`~hnf_cli.operators.sampling.SAMPLERS` (see
        :mod:`~hnf_cli.operators.sampling`); None: the degree's default (``sobol-antithetic``
        linear, ``sobol`` quadratic). The paper's: ``"iid"`` with ``k=256``.
    seed, generator
        Randomness (at most one of them); results do not depend on ``chunk``.
    degree
        1 (linear fit) or 2 (quadratic fit, whose linear terms give the gradient).
    stencil
        Optional explicit ``(k, m)`` scaled-offset stencil shared by all queries
        (overrides ``sampler`` and ``k``).
    chunk, max_memory_mb, progress
        Chunking options of :func:`~hnf_cli.operators.engine.run_chunked`.
    differentiable
        If True (and autograd is enabled) the field is evaluated with autograd on,
        so the result is differentiable w.r.t. the field's parameters; otherwise
        no graph is built.

    Returns
    -------
    torch.Tensor
        ``(N, n, m)`` Jacobian, dtype of ``points``.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import polyfit_jacobian
    >>> A = torch.tensor([[1.0, 0.0, 2.0], [0.0, 3.0, 0.0]])
    >>> J = polyfit_jacobian(lambda x: x @ A.T, torch.zeros(4, 3), sigma=1e-2, seed=0)
    >>> J.shape
    torch.Size([4, 2, 3])
    >>> torch.allclose(J, A.expand(4, 2, 3), atol=1e-4)  # a linear field is fitted exactly
    True
    """
    m = points.shape[-1] if isinstance(points, torch.Tensor) else 0
    s = check_sigma(sigma)
    return fit_chunked(
        field,
        points,
        sigma=s,
        k=k,
        sampler=sampler,
        seed=seed,
        generator=generator,
        degree=degree,
        stencil=stencil,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        progress=progress,
        differentiable=differentiable,
        post=lambda c: gradient_from_coefficients(c, m, s).to(points.dtype),
    )


def polyfit_gradient(
    field: Field,
    points: torch.Tensor,
    *,
    sigma: float,
    k: int | None = None,
    sampler: str | None = None,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    degree: int = 1,
    stencil: torch.Tensor | None = None,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
    differentiable: bool = False,
    first_index: int = 0,
) -> torch.Tensor:
    """Gradient of a scalar field from a local linear (or quadratic) fit.

    Parameters are those of :func:`polyfit_jacobian`; ``field`` must be scalar,
    ``(M, m) -> (M,)`` or ``(M, 1)``.  ``first_index``: global index of ``points[0]``
    (a shard or streamed block draws the samples the whole run would).

    Returns
    -------
    torch.Tensor
        ``(N, m)`` gradient, dtype of ``points``.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import polyfit_gradient
    >>> plane = lambda x: x @ torch.tensor([1.0, 2.0, 3.0])  # any callable is a field
    >>> polyfit_gradient(plane, torch.zeros(2, 3), sigma=1e-2, k=64, seed=0).round(decimals=4)
    tensor([[1., 2., 3.],
            [1., 2., 3.]])
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5
    >>> p = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.3, 0.4]])   # on the sphere
    >>> g = polyfit_gradient(sphere, p, sigma=1e-2, seed=0)   # k = 256 iid samples
    >>> torch.allclose(g, p / 0.5, atol=1e-2)                  # the exact normals
    True
    """
    m = points.shape[-1] if isinstance(points, torch.Tensor) else 0
    s = check_sigma(sigma)

    def post(c: torch.Tensor) -> torch.Tensor:
        if c.shape[-1] != 1:
            raise HnfUsageError(
                f"polyfit_gradient needs a scalar field, got {c.shape[-1]} outputs per point (use polyfit_jacobian)"
            )
        return gradient_from_coefficients(c, m, s)[:, 0, :].to(points.dtype)

    return fit_chunked(
        field,
        points,
        sigma=s,
        k=k,
        sampler=sampler,
        seed=seed,
        generator=generator,
        degree=degree,
        stencil=stencil,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        progress=progress,
        differentiable=differentiable,
        post=post,
        first_index=first_index,
    )


def polyfit_derivatives(
    field: Field,
    points: torch.Tensor,
    *,
    sigma: float,
    k: int | None = None,
    sampler: str | None = None,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    degree: int = 2,
    stencil: torch.Tensor | None = None,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
    differentiable: bool = False,
) -> Derivatives:
    """Gradient and (for ``degree=2``) Hessian of a scalar field from one fit.

    Parameters are those of :func:`polyfit_jacobian` (default ``degree=2``).

    Returns
    -------
    Derivatives
        ``gradient`` ``(N, m)`` and ``hessian`` ``(N, m, m)`` (symmetric; None when
        ``degree=1``), dtype of ``points``.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import polyfit_derivatives
    >>> bowl = lambda x: (x**2).sum(-1)
    >>> d = polyfit_derivatives(bowl, torch.tensor([[0.1, 0.2, 0.3]]), sigma=1e-2, seed=0)
    >>> d.gradient.round(decimals=4)
    tensor([[0.2000, 0.4000, 0.6000]])
    >>> torch.allclose(d.hessian, 2 * torch.eye(3), atol=1e-4)
    True
    >>> polyfit_derivatives(bowl, torch.zeros(1, 3), sigma=1e-2, degree=1, seed=0).hessian is None
    True
    """
    if degree == 1:
        g = polyfit_gradient(
            field,
            points,
            sigma=sigma,
            k=k,
            sampler=sampler,
            seed=seed,
            generator=generator,
            degree=1,
            stencil=stencil,
            chunk=chunk,
            max_memory_mb=max_memory_mb,
            progress=progress,
            differentiable=differentiable,
        )
        return Derivatives(g, None)
    m = points.shape[-1] if isinstance(points, torch.Tensor) else 0
    s = check_sigma(sigma)

    def post(c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if c.shape[-1] != 1:
            raise HnfUsageError(f"the Hessian needs a scalar field, got {c.shape[-1]} outputs per point")
        g = gradient_from_coefficients(c, m, s)[:, 0, :]
        return g.to(points.dtype), hessian_from_coefficients(c, m, s).to(points.dtype)

    g, h = fit_chunked(
        field,
        points,
        sigma=s,
        k=k,
        sampler=sampler,
        seed=seed,
        generator=generator,
        degree=degree,
        stencil=stencil,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        progress=progress,
        differentiable=differentiable,
        post=post,
    )
    return Derivatives(g, h)


def polyfit_hessian(
    field: Field,
    points: torch.Tensor,
    *,
    sigma: float,
    k: int | None = None,
    sampler: str | None = None,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    stencil: torch.Tensor | None = None,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
    differentiable: bool = False,
) -> Derivatives:
    """Gradient ``(N, m)`` and Hessian ``(N, m, m)`` from a quadratic fit.

    Same as :func:`polyfit_derivatives` with ``degree=2``; unpacks as
    ``gradient, hessian = polyfit_hessian(...)``.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import mean_curvature, polyfit_hessian
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5
    >>> p = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.3, 0.4]])
    >>> gradient, hessian = polyfit_hessian(sphere, p, sigma=1e-2, seed=0)
    >>> torch.allclose(mean_curvature(gradient, hessian), torch.tensor(2.0), atol=0.05)  # 1 / radius
    True
    """
    return polyfit_derivatives(
        field,
        points,
        sigma=sigma,
        k=k,
        sampler=sampler,
        seed=seed,
        generator=generator,
        degree=2,
        stencil=stencil,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        progress=progress,
        differentiable=differentiable,
    )
