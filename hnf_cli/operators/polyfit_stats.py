"""The local polynomial fit with a sigma per query point and the fit's own error estimate.

The same fit as :mod:`hnf_cli.operators.polyfit` (same samples, same solve: with one
sigma for all points the coefficients are bit-identical to ``polyfit_gradient`` /
``curvature(..., "polyfit")``), extended in two ways:

* ``sigma`` may be a tensor ``(N,)``: query ``i`` is sampled at ``q_i + sigma_i z``;
* the residuals ``r = y - B c`` of each fit give the noise variance
  ``s^2 = |r|^2 / (k - p)`` and the covariance of the coefficients
  ``Cov(c) = s^2 (B^T B)^-1`` (ordinary least squares).  The gradient's covariance is
  its ``u``-block divided by ``sigma^2``; its part tangent to the surface, divided by
  ``|g|^2``, is the variance of the normal's direction (radians^2), reported in degrees
  as ``normal_uncertainty_deg``.  For curvature the delta method maps ``Cov(c)`` through
  the exact derivative of the mean curvature with respect to the coefficients
  (autograd, float64) to ``mean_curvature_uncertainty`` (1 / length).

What the estimate sees: sampling noise of the fit, the field's grid-scale noise (it is in
the residuals) and the curvature terms a linear fit cannot represent (also in the
residuals, so it grows with curvature times sigma).  What it does not see: the smooth
bias ``~ sigma^2 * third derivatives`` shared by all samples; it is therefore an error
*scale* for ranking points, not a calibrated confidence interval.

Units: ``points`` and ``sigma`` in field coordinates, as in :mod:`~hnf_cli.operators.polyfit`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.methods import check_fit_k, fit_samples
from hnf_cli.operators.curvature import mean_curvature
from hnf_cli.operators.engine import check_points, run_chunked
from hnf_cli.operators.polyfit import (
    _field_values,
    check_sigma,
    design_matrix,
    hessian_from_coefficients,
    n_coefficients,
    shared_operator,
    solve_least_squares,
)
from hnf_cli.operators.sampling import make_sampler

Field = Callable[[torch.Tensor], torch.Tensor]
Progress = Callable[[int], object]

__all__ = ["FitStats", "polyfit_with_uncertainty"]


class FitStats(NamedTuple):
    """Results of :func:`polyfit_with_uncertainty` (dtype of the points unless noted)."""

    gradient: torch.Tensor
    """``(N, m)`` fitted gradient."""
    hessian: torch.Tensor | None
    """``(N, m, m)`` fitted Hessian (degree 2), else None."""
    normal_uncertainty_deg: torch.Tensor
    """``(N,)`` standard deviation of the normal's direction, degrees."""
    mean_curvature_uncertainty: torch.Tensor | None
    """``(N,)`` standard deviation of the mean curvature (degree 2, m = 3), else None."""
    residual_rms: torch.Tensor
    """``(N,)`` root-mean-square residual of the fit (field units)."""


def _sigma_column(sigma: float | torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    if isinstance(sigma, torch.Tensor):
        s = sigma.detach().to(device=points.device, dtype=torch.float64).reshape(-1)
        if s.shape[0] != points.shape[0]:
            raise HnfUsageError(f"sigma has {s.shape[0]} values for {points.shape[0]} points")
        if not bool(torch.isfinite(s).all()) or bool((s <= 0).any()):
            raise HnfUsageError("every per-point sigma must be a finite number > 0")
        return s
    return torch.full((points.shape[0],), check_sigma(sigma), dtype=torch.float64, device=points.device)


def _normal_std_deg(grad: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """Angular std (deg) of ``grad`` ``(n, m)`` with covariance ``cov`` ``(n, m, m)``."""
    norm2 = grad.pow(2).sum(-1).clamp_min(1e-300)
    n = grad / norm2.sqrt().unsqueeze(-1)
    eye = torch.eye(grad.shape[1], dtype=grad.dtype, device=grad.device)
    proj = eye - n.unsqueeze(-1) * n.unsqueeze(-2)
    tangential = torch.einsum("nij,njk,nki->n", proj, cov, proj)
    return torch.rad2deg(torch.sqrt(tangential.clamp_min(0) / norm2))


def _mean_curvature_std(coef: torch.Tensor, cov: torch.Tensor, m: int, sigma: torch.Tensor) -> torch.Tensor:
    """Delta-method std of the mean curvature of coefficients ``(n, p)`` with covariance ``(n, p, p)``."""
    with torch.enable_grad():
        c = coef.detach().clone().requires_grad_(True)
        g = c[:, 1 : 1 + m] / sigma.unsqueeze(-1)
        hess = hessian_from_coefficients(c.unsqueeze(-1), m, 1.0) / sigma.view(-1, 1, 1) ** 2
        h = mean_curvature(g, hess)
        (jac,) = torch.autograd.grad(h.sum(), c)
    var = torch.einsum("np,npq,nq->n", jac, cov, jac)
    return var.clamp_min(0).sqrt()


def polyfit_with_uncertainty(
    field: Field,
    points: torch.Tensor,
    *,
    sigma: float | torch.Tensor,
    k: int | None = None,
    sampler: str | None = None,
    seed: int | None = 0,
    degree: int = 1,
    chunk: int | None = None,
    max_memory_mb: float | None = None,
    progress: Progress | None = None,
    first_index: int = 0,
) -> FitStats:
    """Local polynomial fit of a scalar field with per-point sigma and uncertainty.

    Parameters
    ----------
    field
        Scalar field ``(M, m) -> (M,)`` or ``(M, 1)``.
    points
        ``(N, m)`` query points.
    sigma
        One length (> 0) or a tensor ``(N,)`` of lengths, field units.
    k, sampler, seed, degree, chunk, max_memory_mb, progress
        As in :func:`~hnf_cli.operators.polyfit.polyfit_gradient` (degree 2 also gives
        the Hessian and the mean curvature's uncertainty).
    first_index
        Global index of ``points[0]`` when they are a block of a larger query set (a shard,
        a streamed block, a Dask task): the samples drawn are the whole run's.

    Returns
    -------
    FitStats

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators.polyfit_stats import polyfit_with_uncertainty
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5
    >>> p = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.3, 0.4]])
    >>> fit = polyfit_with_uncertainty(sphere, p, sigma=torch.tensor([1e-2, 2e-2]), seed=0)
    >>> torch.allclose(fit.gradient, p / 0.5, atol=1e-2), fit.normal_uncertainty_deg.shape
    (True, torch.Size([2]))
    """
    check_points(points)
    n_all, m = points.shape
    if degree not in (1, 2):
        raise HnfUsageError(f"degree must be 1 (linear) or 2 (quadratic), got {degree!r}")
    sampler, k = fit_samples("linear" if degree == 1 else "quadratic", sampler, k)
    check_fit_k(k, degree, m)
    sig = _sigma_column(sigma, points)
    smp = make_sampler(sampler, int(k), m, seed=seed, device=points.device, first_index=first_index)
    op = shared_operator(smp.stencil, degree) if smp.name == "shared" else None
    p = n_coefficients(m, degree)
    with_curvature = degree == 2 and m == 3
    packed = torch.cat([points.detach().to(torch.float64), sig.unsqueeze(-1)], dim=1)

    def run(qs: torch.Tensor, start: int):
        q64, s = qs[:, :m], qs[:, m]
        n = q64.shape[0]
        q = q64.to(points.dtype)
        z = smp.stencil.unsqueeze(0).expand(n, k, m) if op is not None else smp(start, start + n)
        x = (q.to(torch.float64).unsqueeze(1) + s.view(n, 1, 1) * z).to(points.dtype)
        with torch.no_grad():
            y = _field_values(field, x.reshape(n * k, m), n, k).to(torch.float64)
        if y.shape[-1] != 1:
            raise HnfUsageError(f"the fit's uncertainty needs a scalar field, got {y.shape[-1]} outputs per point")
        y = y - y.mean(dim=1, keepdim=True)
        u = (x.to(torch.float64) - q.to(torch.float64).unsqueeze(1)) / s.view(n, 1, 1)
        b = design_matrix(u, degree)
        coef = torch.einsum("pk,nkr->npr", op, y) if op is not None else solve_least_squares(b, y)
        resid = y - b @ coef
        s2 = resid.pow(2).sum(dim=(1, 2)) / max(k - p, 1)
        gram = b.transpose(-1, -2) @ b
        chol, info = torch.linalg.cholesky_ex(gram)
        gram_inv = torch.cholesky_inverse(chol)
        if bool((info != 0).any()):
            gram_inv[info != 0] = torch.linalg.pinv(gram[info != 0], hermitian=True)
        cov = s2.view(n, 1, 1) * gram_inv
        grad = coef[:, 1 : 1 + m, 0] / s.unsqueeze(-1)
        cov_g = cov[:, 1 : 1 + m, 1 : 1 + m] / (s * s).view(n, 1, 1)
        outs = [grad.to(points.dtype), _normal_std_deg(grad, cov_g).to(points.dtype),
                s2.sqrt().to(points.dtype)]
        if degree == 2:
            hess = hessian_from_coefficients(coef, m, 1.0) / (s * s).view(n, 1, 1)
            outs.append(hess.to(points.dtype))
            if with_curvature:
                outs.append(_mean_curvature_std(coef[..., 0], cov, m, s).to(points.dtype))
        return tuple(outs)

    out = run_chunked(run, packed, chunk=chunk, max_memory_mb=max_memory_mb, samples_per_point=int(k),
                      bytes_per_sample=4096 + 8 * (p + 2 * m) + 8 * p, align=smp.block, progress=progress)
    grad, unc, rms = out[0], out[1], out[2]
    hess = out[3] if degree == 2 else None
    h_unc = out[4] if with_curvature else None
    return FitStats(grad, hess, unc, h_unc, rms)

