"""Baseline differential operators: AD, FD, GAD and SFD.

All take ``field`` (callable ``(M, m) -> (M,)`` or ``(M, 1)``) and ``points``
``(N, m)``, chunk through :func:`~hnf_cli.operators.engine.run_chunked` and return
tensors in the dtype and on the device of ``points``.  Gradients are in field units
per length, Hessians per length squared; steps ``h`` and widths ``sigma`` in length
units.  The field must act pointwise (no interaction between rows), which is what
lets AD use the gradient of the sum of the outputs.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.methods import fit_samples
from hnf_cli.operators.engine import check_points, run_chunked
from hnf_cli.operators.polyfit import Derivatives, check_sigma
from hnf_cli.operators.sampling import make_sampler

Field = Callable[[torch.Tensor], torch.Tensor]
Progress = Callable[[int], object]


def _scalar(y: torch.Tensor, n: int) -> torch.Tensor:
    """Check a scalar field's output and flatten it to ``(n,)``."""
    if not isinstance(y, torch.Tensor):
        raise HnfUsageError(f"the field must return a torch.Tensor, got {type(y).__name__}")
    if not (y.ndim == 1 or (y.ndim == 2 and y.shape[1] == 1)) or y.shape[0] != n:
        raise HnfUsageError(f"expected a scalar field returning ({n},) or ({n}, 1) values, got shape {tuple(y.shape)}")
    return y.reshape(n)


def _check_h(h: float | None) -> float:
    return check_sigma(h, name="the finite-difference step h")


def _check_count(value: int, name: str) -> int:
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise HnfUsageError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _ad_kernel(field: Field, x: torch.Tensor, create_graph: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """AD gradient at ``x`` (must require grad): returns (values (n,), grad (n, m)).

    When no graph is kept, an hnf field's closed-form gradient is asked first (equal to
    autograd's to float32 rounding): ``no_grad_value_and_gradient`` of a compiled field, else
    ``value_and_gradient`` under ``torch.no_grad`` (eager: no autograd graph to record, about
    2x faster than a backward on the default ngp field). A vector field, or a field whose
    compilation failed, goes through autograd as before.
    """
    if not create_graph:
        result = None
        fast = getattr(field, "no_grad_value_and_gradient", None)
        if fast is not None:
            result = fast(x)
        if result is None and hasattr(field, "value_and_gradient"):
            with torch.no_grad():
                result = field.value_and_gradient(x.detach())
        if result is not None and result[1].shape == x.shape:
            return _scalar(result[0], x.shape[0]), result[1]
    y = _scalar(field(x), x.shape[0])
    (g,) = torch.autograd.grad(y.sum(), x, create_graph=create_graph)
    return y, g


def autodiff_gradient(
    field: Field,
    points: torch.Tensor,
    *,
    create_graph: bool = False,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
) -> torch.Tensor:
    """Gradient by automatic differentiation.

    Parameters
    ----------
    field
        Scalar field (differentiable in its input).
    points
        ``(N, m)`` query points.
    create_graph
        Keep the graph (for losses on the gradient, e.g. fine-tuning or eikonal);
        then the whole batch is done in one piece and, if ``points`` requires grad,
        the gradient is also differentiable w.r.t. the points.
    chunk, max_memory_mb, progress
        Chunking (ignored when ``create_graph``).

    Returns
    -------
    torch.Tensor
        ``(N, m)`` gradient.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import autodiff_gradient
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5           # any callable is a field
    >>> p = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.3, 0.4]])
    >>> autodiff_gradient(sphere, p).round(decimals=4)     # exact here; noisy on hybrid fields
    tensor([[1.0000, 0.0000, 0.0000],
            [0.0000, 0.6000, 0.8000]])
    """
    check_points(points)
    if create_graph:
        x = points if points.requires_grad else points.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            return _ad_kernel(field, x, True)[1]

    def run(q: torch.Tensor, start: int) -> torch.Tensor:
        x = q.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            return _ad_kernel(field, x, False)[1].detach()

    return run_chunked(
        run,
        points,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        samples_per_point=2,
        progress=progress,
    )


def _ad_hessian(field: Field, x: torch.Tensor, create_graph: bool) -> tuple[torch.Tensor, torch.Tensor]:
    _, g = _ad_kernel(field, x, True)
    m = x.shape[1]
    rows = []
    for i in range(m):
        (hi,) = torch.autograd.grad(
            g[:, i].sum(),
            x,
            create_graph=create_graph,
            retain_graph=True,
            allow_unused=True,
        )
        rows.append(torch.zeros_like(x) if hi is None else hi)
    return g, torch.stack(rows, dim=1)


def ad_hessian_kernel(
    field: Field,
) -> Callable[[torch.Tensor, int], tuple[torch.Tensor, torch.Tensor]]:
    """Chunk kernel ``(q (n, m), start) -> (gradient, Hessian)`` by double backward."""

    def run(q: torch.Tensor, start: int) -> tuple[torch.Tensor, torch.Tensor]:
        x = q.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            g, h = _ad_hessian(field, x, False)
        return g.detach(), h.detach()

    return run


def autodiff_hessian(
    field: Field,
    points: torch.Tensor,
    *,
    create_graph: bool = False,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
) -> Derivatives:
    """Gradient ``(N, m)`` and Hessian ``(N, m, m)`` by double backward.

    Meaningless on grid fields with ReLU MLPs (their pure second derivatives vanish
    almost everywhere); provided for analytic and smooth fields.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import autodiff_hessian
    >>> bowl = lambda x: (x**2).sum(-1)
    >>> gradient, hessian = autodiff_hessian(bowl, torch.tensor([[0.1, 0.2, 0.3]]))
    >>> gradient.round(decimals=4)
    tensor([[0.2000, 0.4000, 0.6000]])
    >>> torch.equal(hessian, 2 * torch.eye(3).expand(1, 3, 3))
    True
    """
    check_points(points)
    if create_graph:
        x = points if points.requires_grad else points.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            return Derivatives(*_ad_hessian(field, x, True))
    g, h = run_chunked(
        ad_hessian_kernel(field),
        points,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        samples_per_point=2 * points.shape[1],
        progress=progress,
    )
    return Derivatives(g, h)


def _eval(field: Field, x: torch.Tensor) -> torch.Tensor:
    """Field values at ``(n, s, m)`` points -> ``(n, s)`` float64."""
    n, s, m = x.shape
    return _scalar(field(x.reshape(n * s, m)), n * s).reshape(n, s).to(torch.float64)


def finite_difference_gradient(
    field: Field,
    points: torch.Tensor,
    *,
    h: float,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
) -> torch.Tensor:
    """Central-difference gradient ``(f(q + h e_i) - f(q - h e_i)) / (2h)``.

    Parameters
    ----------
    h
        Step (length units, > 0); 2m field samples per query.

    Returns
    -------
    torch.Tensor
        ``(N, m)`` gradient.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import finite_difference_gradient
    >>> plane = lambda x: x @ torch.tensor([1.0, 2.0, 3.0])
    >>> finite_difference_gradient(plane, torch.zeros(2, 3), h=1e-2).round(decimals=4)
    tensor([[1., 2., 3.],
            [1., 2., 3.]])
    """
    check_points(points)
    h = _check_h(h)
    m = points.shape[1]

    def run(q: torch.Tensor, start: int) -> torch.Tensor:
        eye = h * torch.eye(m, dtype=torch.float64, device=q.device)
        steps = torch.cat([eye, -eye], 0)  # (2m, m)
        x = (q.detach().to(torch.float64).unsqueeze(1) + steps).to(q.dtype)
        with torch.no_grad():
            y = _eval(field, x)
        return ((y[:, :m] - y[:, m:]) / (2 * h)).to(q.dtype)

    return run_chunked(
        run,
        points,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        samples_per_point=2 * m,
        progress=progress,
    )


def fd_hessian_kernel(
    field: Field, h: float, m: int
) -> Callable[[torch.Tensor, int], tuple[torch.Tensor, torch.Tensor]]:
    """Chunk kernel ``(q (n, m), start) -> (gradient (n, m), Hessian (n, m, m))``."""
    iu = torch.triu_indices(m, m, offset=1)
    npairs = iu.shape[1]

    def run(q: torch.Tensor, start: int) -> tuple[torch.Tensor, torch.Tensor]:
        dev = q.device
        eye = torch.eye(m, dtype=torch.float64, device=dev)
        i, j = iu[0].to(dev), iu[1].to(dev)
        ei, ej = eye[i], eye[j]
        steps = (
            torch.cat(
                [
                    torch.zeros(1, m, dtype=torch.float64, device=dev),
                    eye,
                    -eye,
                    ei + ej,
                    ei - ej,
                    -ei + ej,
                    -ei - ej,
                ],
                0,
            )
            * h
        )
        x = (q.detach().to(torch.float64).unsqueeze(1) + steps).to(q.dtype)
        with torch.no_grad():
            y = _eval(field, x)
        f0 = y[:, :1]
        fp, fm = y[:, 1 : 1 + m], y[:, 1 + m : 1 + 2 * m]
        o = 1 + 2 * m
        fpp, fpm = y[:, o : o + npairs], y[:, o + npairs : o + 2 * npairs]
        fmp, fmm = y[:, o + 2 * npairs : o + 3 * npairs], y[:, o + 3 * npairs :]
        g = (fp - fm) / (2 * h)
        hess = y.new_zeros((q.shape[0], m, m))
        idx = torch.arange(m, device=dev)
        hess[:, idx, idx] = (fp - 2 * f0 + fm) / h**2
        mixed = (fpp - fpm - fmp + fmm) / (4 * h**2)
        hess[:, i, j] = mixed
        hess[:, j, i] = mixed
        return g.to(q.dtype), hess.to(q.dtype)

    return run


def finite_difference_hessian(
    field: Field,
    points: torch.Tensor,
    *,
    h: float,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
) -> Derivatives:
    """Gradient and Hessian from the standard central stencils.

    ``g_i = (f(+e_i) - f(-e_i)) / 2h``, ``H_ii = (f(+e_i) - 2 f(0) + f(-e_i)) / h^2``,
    ``H_ij = (f(+e_i+e_j) - f(+e_i-e_j) - f(-e_i+e_j) + f(-e_i-e_j)) / 4h^2``
    (offsets scaled by ``h``); ``1 + 2m^2`` samples per query, exact on quadratics
    up to rounding.

    Returns
    -------
    Derivatives
        ``(N, m)`` gradient and ``(N, m, m)`` symmetric Hessian.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import finite_difference_hessian
    >>> bowl = lambda x: (x**2).sum(-1)
    >>> d = finite_difference_hessian(bowl, torch.tensor([[0.1, 0.2, 0.3]]), h=1e-2)
    >>> d.gradient.round(decimals=4)
    tensor([[0.2000, 0.4000, 0.6000]])
    >>> torch.allclose(d.hessian, 2 * torch.eye(3), atol=1e-3)  # exact up to float32 rounding
    True
    """
    check_points(points)
    h = _check_h(h)
    m = points.shape[1]
    g, hess = run_chunked(
        fd_hessian_kernel(field, h, m),
        points,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        samples_per_point=1 + 2 * m * m,
        progress=progress,
    )
    return Derivatives(g, hess)


def gaussian_autodiff_gradient(
    field: Field,
    points: torch.Tensor,
    *,
    sigma: float,
    k: int | None = None,
    sampler: str | None = None,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
    first_index: int = 0,
) -> torch.Tensor:
    """GAD: mean of the AD gradients at ``k`` samples from ``N(q, sigma^2 I)``.

    An unbiased estimate of the gradient of the field convolved with a Gaussian of
    width ``sigma``.  ``sampler``/``seed``/``generator``/``first_index`` as for the polynomial fit.

    Returns
    -------
    torch.Tensor
        ``(N, m)`` gradient.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import gaussian_autodiff_gradient
    >>> plane = lambda x: x @ torch.tensor([1.0, 2.0, 3.0])
    >>> gaussian_autodiff_gradient(plane, torch.zeros(2, 3), sigma=1e-2, k=64, seed=0).round(decimals=4)
    tensor([[1., 2., 3.],
            [1., 2., 3.]])
    """
    check_points(points)
    sigma = check_sigma(sigma)
    sampler, k = fit_samples("gad", sampler, k)
    k = _check_count(k, "k")
    m = points.shape[1]
    smp = make_sampler(sampler, k, m, seed=seed, generator=generator, device=points.device, first_index=first_index)

    def run(q: torch.Tensor, start: int) -> torch.Tensor:
        n = q.shape[0]
        z = smp(start, start + n)
        x = (q.detach().to(torch.float64).unsqueeze(1) + sigma * z).to(q.dtype)
        x = x.reshape(n * k, m).requires_grad_(True)
        with torch.enable_grad():
            _, g = _ad_kernel(field, x, False)
        return g.detach().reshape(n, k, m).to(torch.float64).mean(1).to(q.dtype)

    return run_chunked(
        run,
        points,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        samples_per_point=2 * k,
        align=smp.block,
        progress=progress,
    )


def stochastic_finite_difference_gradient(
    field: Field,
    points: torch.Tensor,
    *,
    h: float,
    samples: int = 1,
    seed: int | None = None,
    generator: torch.Generator | None = None,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
    first_index: int = 0,
) -> torch.Tensor:
    """SFD (Deliot et al.): central differences along random unit directions.

    Each sample draws ``v`` uniformly on the unit sphere and estimates
    ``m * (f(q + h v) - f(q - h v)) / (2h) * v``; since ``E[v v^T] = I / m`` this is
    unbiased for the gradient (up to the O(h^2) FD error).  ``samples=1`` is SFD,
    ``samples=256`` SFD_256 (the mean of 256 such estimates).  ``first_index``: global
    index of ``points[0]`` (see :class:`~hnf_cli.operators.sampling.OffsetSampler`).

    Returns
    -------
    torch.Tensor
        ``(N, m)`` gradient.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import stochastic_finite_difference_gradient
    >>> plane = lambda x: x @ torch.tensor([1.0, 2.0, 3.0])
    >>> g = stochastic_finite_difference_gradient(plane, torch.zeros(4096, 3), h=1e-2, seed=0)
    >>> bool((g - torch.tensor([1.0, 2.0, 3.0])).norm(dim=-1).mean() > 1)  # one direction: noisy
    True
    >>> torch.allclose(g.mean(0), torch.tensor([1.0, 2.0, 3.0]), atol=0.2)  # but unbiased
    True
    """
    check_points(points)
    h = _check_h(h)
    samples = _check_count(samples, "samples")
    m = points.shape[1]
    smp = make_sampler("iid", samples, m, seed=seed, generator=generator, device=points.device,
                       first_index=first_index)

    def run(q: torch.Tensor, start: int) -> torch.Tensor:
        n = q.shape[0]
        v = smp(start, start + n)
        v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        q64 = q.detach().to(torch.float64).unsqueeze(1)
        x = torch.cat([q64 + h * v, q64 - h * v], 1).to(q.dtype)
        with torch.no_grad():
            y = _eval(field, x)
        d = (y[:, :samples] - y[:, samples:]) / (2 * h)  # (n, s)
        est = m * (d.unsqueeze(-1) * v).mean(1)
        return est.to(q.dtype)

    return run_chunked(
        run,
        points,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        samples_per_point=2 * samples,
        align=smp.block,
        progress=progress,
    )


__all__ = [
    "autodiff_gradient",
    "autodiff_hessian",
    "finite_difference_gradient",
    "finite_difference_hessian",
    "gaussian_autodiff_gradient",
    "stochastic_finite_difference_gradient",
]
