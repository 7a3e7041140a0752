"""The dispatchers :func:`gradient` and :func:`curvature`: one entry point per derivative
order that picks the operator by name (see :mod:`hnf_cli.methods`) and chunks
through :func:`~hnf_cli.operators.engine.run_chunked`."""

from __future__ import annotations

from collections.abc import Callable

import torch

import hnf_cli.operators.curvature as _curv
from hnf_cli.errors import HnfUsageError
from hnf_cli.methods import CURVATURE_METHODS, GRADIENT_METHODS
from hnf_cli.operators.baselines import (
    ad_hessian_kernel,
    autodiff_gradient,
    fd_hessian_kernel,
    finite_difference_gradient,
    gaussian_autodiff_gradient,
    stochastic_finite_difference_gradient,
)
from hnf_cli.operators.engine import check_points, run_chunked
from hnf_cli.operators.polyfit import (
    check_sigma,
    fit_chunked,
    gradient_from_coefficients,
    hessian_from_coefficients,
    polyfit_gradient,
)
from hnf_cli.operators.sampling import check_sampler

Field = Callable[[torch.Tensor], torch.Tensor]
Progress = Callable[[int], object]

CURVATURE_QUANTITIES: tuple[str, ...] = (
    "mean",
    "gaussian",
    "laplacian",
    "principal",
    "hessian",
)
"""Quantities accepted by :func:`curvature`."""


def _unknown(kind: str, value: object, choices) -> HnfUsageError:
    return HnfUsageError(f"unknown {kind} {value!r}; choose one of: {', '.join(sorted(choices))}")


def gradient(
    field: Field,
    points: torch.Tensor,
    method: str,
    *,
    sigma: float | None = None,
    h: float | None = None,
    k: int | None = None,
    sampler: str | None = None,
    seed: int | None = 0,
    degree: int = 1,
    samples: int | None = None,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
    first_index: int = 0,
) -> torch.Tensor:
    """Gradient ``(N, m)`` of a scalar field by the named method.

    Parameters
    ----------
    method
        ``"ad"`` (autodiff), ``"fd"`` (central differences, needs ``h``),
        ``"gad"`` (Gaussian-averaged AD, needs ``sigma``; ``k``, ``sampler``),
        ``"sfd"`` (stochastic FD, needs ``h``; ``samples`` directions, default 1)
        or ``"polyfit"`` (local polynomial fit, needs ``sigma``; ``k``,
        ``sampler``, ``degree``).
    sigma, h
        Sample width / FD step, length units.  Options a method does not use are
        ignored.
    seed
        Seed of the stochastic methods (default 0: reproducible).
    chunk, max_memory_mb, progress
        Chunking, see :func:`~hnf_cli.operators.engine.run_chunked`.
    first_index
        Global index of ``points[0]`` when ``points`` is a slice (shard, streamed block)
        of a larger query set: query ``i`` gets the random samples of query
        ``first_index + i``, so slices reproduce the whole run bit for bit.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import gradient
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5
    >>> p = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.3, 0.4]])
    >>> gradient(sphere, p, "fd", h=1e-2).round(decimals=3)
    tensor([[1.0000, 0.0000, 0.0000],
            [0.0000, 0.6000, 0.8000]])
    >>> torch.allclose(gradient(sphere, p, "polyfit", sigma=1e-2), p / 0.5, atol=1e-2)
    True
    """
    check_points(points)
    chunking = dict(chunk=chunk, max_memory_mb=max_memory_mb, progress=progress)
    if method == "ad":
        return autodiff_gradient(field, points, **chunking)
    if method == "fd":
        return finite_difference_gradient(field, points, h=_need(h, "h", method), **chunking)
    if method == "native":  # the field's framework's own stencil and epsilon (hnf_cli.operators.native)
        from hnf_cli.operators.native import field_native_gradient

        return field_native_gradient(field, points, **chunking)
    if method == "sfd":
        return stochastic_finite_difference_gradient(
            field,
            points,
            h=_need(h, "h", method),
            samples=1 if samples is None else samples,
            seed=seed,
            first_index=first_index,
            **chunking,
        )
    if method == "gad":
        if sampler is not None:
            check_sampler(sampler)
        return gaussian_autodiff_gradient(
            field,
            points,
            sigma=_need(sigma, "sigma", method),
            k=k,
            sampler=sampler,
            seed=seed,
            first_index=first_index,
            **chunking,
        )
    if method == "polyfit":
        if sampler is not None:
            check_sampler(sampler)
        return polyfit_gradient(
            field,
            points,
            sigma=_need(sigma, "sigma", method),
            k=k,
            sampler=sampler,
            seed=seed,
            degree=degree,
            first_index=first_index,
            **chunking,
        )
    raise _unknown("gradient method", method, GRADIENT_METHODS)


def _need(value: float | None, name: str, method: str) -> float:
    if value is None:
        raise HnfUsageError(f"method {method!r} needs {name} (none given)")
    return check_sigma(value, name=name)


def curvature_quantity(quantity: str, g: torch.Tensor, hess: torch.Tensor) -> torch.Tensor:
    """A curvature quantity (see :func:`curvature`) from a gradient ``(N, m)`` and Hessian ``(N, m, m)``."""
    if quantity == "mean":
        return _curv.mean_curvature(g, hess)
    if quantity == "gaussian":
        return _curv.gaussian_curvature(g, hess)
    if quantity == "laplacian":
        return _curv.laplacian(hess)
    if quantity == "principal":
        return _curv.principal_curvatures(g, hess)
    return hess


def curvature(
    field: Field,
    points: torch.Tensor,
    quantity: str,
    method: str = "polyfit",
    *,
    sigma: float | None = None,
    h: float | None = None,
    k: int | None = None,
    sampler: str | None = None,
    seed: int | None = 0,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
    first_index: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Second-order quantity of a scalar field and the gradient it used.

    Parameters
    ----------
    quantity
        ``"mean"`` / ``"gaussian"`` curvature ``(N,)``, ``"laplacian"`` ``(N,)``,
        ``"principal"`` curvatures ``(N, m - 1)`` (descending) or ``"hessian"``
        ``(N, m, m)``.  Sign convention in :mod:`hnf_cli.operators.curvature`.
    method
        ``"polyfit"`` (quadratic fit, needs ``sigma``; ``k`` must exceed
        ``(m+1)(m+2)/2``), ``"fd"`` (central-difference Hessian, needs ``h``) or
        ``"ad"`` (double backward; smooth fields only).
    first_index
        Global index of ``points[0]``, as for :func:`gradient`.

    Returns
    -------
    tuple of torch.Tensor
        ``(values, gradient)``; the gradient ``(N, m)`` comes from the same fit or
        stencil.  Per chunk only the requested quantity is kept, so memory stays
        bounded for large N.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import curvature
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5
    >>> p = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.3, 0.4]])
    >>> values, g = curvature(sphere, p, "mean", sigma=1e-2)   # quadratic polynomial fit
    >>> torch.allclose(values, torch.tensor(2.0), atol=0.05)      # 1 / radius
    True
    >>> values, g = curvature(sphere, p, "principal", "fd", h=1e-2)
    >>> values.shape
    torch.Size([2, 2])
    """
    check_points(points)
    if quantity not in CURVATURE_QUANTITIES:
        raise _unknown("curvature quantity", quantity, CURVATURE_QUANTITIES)
    if method not in CURVATURE_METHODS:
        raise _unknown("curvature method", method, CURVATURE_METHODS)
    m = points.shape[1]
    if quantity in ("mean", "gaussian", "principal") and m < 2:
        raise HnfUsageError(f"{quantity} curvature needs m >= 2, got m = {m}")

    if method == "polyfit":
        s = _need(sigma, "sigma", method)
        if sampler is not None:
            check_sampler(sampler)

        def post(c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            if c.shape[-1] != 1:
                raise HnfUsageError("curvature needs a scalar field")
            g = gradient_from_coefficients(c, m, s)[:, 0, :].to(points.dtype)
            hess = hessian_from_coefficients(c, m, s).to(points.dtype)
            return curvature_quantity(quantity, g, hess), g

        values, g = fit_chunked(
            field,
            points,
            sigma=s,
            k=k,
            sampler=sampler,
            seed=seed,
            generator=None,
            degree=2,
            stencil=None,
            chunk=chunk,
            max_memory_mb=max_memory_mb,
            progress=progress,
            differentiable=False,
            post=post,
            first_index=first_index,
        )
        return values, g

    if method == "fd":
        kernel = fd_hessian_kernel(field, _need(h, "h", method), m)
        samples = 1 + 2 * m * m
    else:
        kernel = ad_hessian_kernel(field)
        samples = 2 * m

    def run(q: torch.Tensor, start: int) -> tuple[torch.Tensor, torch.Tensor]:
        g, hess = kernel(q, start)
        return curvature_quantity(quantity, g, hess), g

    values, g = run_chunked(
        run,
        points,
        chunk=chunk,
        max_memory_mb=max_memory_mb,
        samples_per_point=samples,
        progress=progress,
    )
    return values, g
