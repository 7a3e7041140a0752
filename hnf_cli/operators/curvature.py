"""Curvatures of the level sets of a scalar field from its gradient and Hessian.

Inputs: gradient ``g`` ``(N, m)`` and Hessian ``H`` ``(N, m, m)`` at the same points
(from any operator: polynomial fit, FD, AD).  Computed in float64, returned in the
dtype of ``g``.  Curvatures are in 1 / length.

Sign convention: the unit normal is ``n = +g / |g|`` (outward for an SDF that is
negative inside) and the shape operator is ``S = P H P / |g|`` restricted to the
tangent space, ``P = I - n n^T``.  Convex surfaces have positive curvatures: the
sphere SDF ``|x| - r`` gives mean curvature ``+1/r``, Gaussian ``1/r^2`` and
principal curvatures ``(1/r, 1/r)`` on its zero set.

Dimension: for ``m = 3`` the level sets are surfaces (two principal curvatures);
for ``m = 2`` they are curves, the mean and Gaussian curvatures both reduce to the
signed curvature of the curve (``+1/r`` on a circle); in general ``m`` the mean
curvature is the mean of the ``m - 1`` principal curvatures and the Gaussian
curvature their product.
"""

from __future__ import annotations

import torch

from hnf_cli.errors import HnfUsageError


def _check(g: torch.Tensor, hess: torch.Tensor) -> int:
    if g.ndim != 2 or hess.ndim != 3 or hess.shape != (g.shape[0], g.shape[1], g.shape[1]):
        raise HnfUsageError(
            f"expected gradient (N, m) and Hessian (N, m, m), got {tuple(g.shape)} and {tuple(hess.shape)}"
        )
    if g.shape[1] < 2:
        raise HnfUsageError("curvature needs a spatial dimension m >= 2")
    return g.shape[1]


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise dot product over the (small) last axis, summed in a fixed order.

    Written as a loop of elementwise adds so that each row's result does not depend
    on how many rows are processed together (chunked == unchunked, bit for bit).
    """
    out = a[..., 0] * b[..., 0]
    for i in range(1, a.shape[-1]):
        out = out + a[..., i] * b[..., i]
    return out


def _quadratic_form(g: torch.Tensor, hess: torch.Tensor) -> torch.Tensor:
    """``g^T H g`` per row, ``(N, m), (N, m, m) -> (N,)``, in a fixed order."""
    m = g.shape[-1]
    out = torch.zeros_like(g[..., 0])
    for i in range(m):
        out = out + g[..., i] * _dot(hess[..., i, :], g)
    return out


def laplacian(hess: torch.Tensor) -> torch.Tensor:
    """Trace of the Hessian: ``(N, m, m) -> (N,)`` (field units per length^2).

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import autodiff_hessian, laplacian
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5              # radius 0.5
    >>> g, hess = autodiff_hessian(sphere, torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.3, 0.4]]))
    >>> laplacian(hess).round(decimals=4)                      # 2/r for |x| - r in 3D
    tensor([4., 4.])
    """
    out = hess[..., 0, 0]
    for i in range(1, hess.shape[-1]):
        out = out + hess[..., i, i]
    return out


def mean_curvature(g: torch.Tensor, hess: torch.Tensor) -> torch.Tensor:
    """Mean curvature ``(|g|^2 tr H - g^T H g) / ((m - 1) |g|^3)``, shape ``(N,)``.

    For ``m = 3`` this is ``(|g|^2 tr H - g^T H g) / (2 |g|^3)``; for ``m = 2`` the
    curvature of the level curve, ``(|g|^2 tr H - g^T H g) / |g|^3``.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import autodiff_hessian, mean_curvature
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5              # radius 0.5
    >>> g, hess = autodiff_hessian(sphere, torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.3, 0.4]]))
    >>> mean_curvature(g, hess).round(decimals=4)             # +1/r
    tensor([2., 2.])
    """
    m = _check(g, hess)
    g64, h64 = g.to(torch.float64), hess.to(torch.float64)
    n2 = _dot(g64, g64)
    ghg = _quadratic_form(g64, h64)
    out = (n2 * laplacian(h64) - ghg) / ((m - 1) * n2 * n2.sqrt())
    return out.to(g.dtype)


def gaussian_curvature(g: torch.Tensor, hess: torch.Tensor) -> torch.Tensor:
    """Gaussian curvature ``-det([[H, g], [g^T, 0]]) / |g|^(m+1)``, shape ``(N,)``.

    For ``m = 3`` this equals ``g^T adj(H) g / |g|^4`` (product of the two principal
    curvatures); for ``m = 2`` it equals the curve's curvature.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import autodiff_hessian, gaussian_curvature
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5              # radius 0.5
    >>> g, hess = autodiff_hessian(sphere, torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.3, 0.4]]))
    >>> gaussian_curvature(g, hess).round(decimals=4)         # +1/r^2
    tensor([4., 4.])
    """
    m = _check(g, hess)
    g64, h64 = g.to(torch.float64), hess.to(torch.float64)
    n = g.shape[0]
    border = h64.new_zeros((n, m + 1, m + 1))
    border[:, :m, :m] = h64
    border[:, :m, m] = g64
    border[:, m, :m] = g64
    n2 = _dot(g64, g64)
    norm = n2.sqrt()
    denom = norm
    for _ in range(m):  # |g|^(m+1) by exact-rounded products, no vectorised pow
        denom = denom * norm
    out = -torch.linalg.det(border) / denom
    return out.to(g.dtype)


def tangent_basis(g: torch.Tensor) -> torch.Tensor:
    """Orthonormal basis of the plane orthogonal to ``g``: ``(N, m) -> (N, m, m-1)``.

    Columns of the Householder reflection that maps ``n = g/|g|`` to a multiple of the
    last axis (the reflection is chosen to avoid cancellation).
    """
    m = g.shape[1]
    n = g / _dot(g, g).sqrt().unsqueeze(-1)
    sign = torch.where(n[:, -1:] >= 0, 1.0, -1.0).to(n.dtype)
    w = n.clone()
    w[:, -1:] += sign
    eye = torch.eye(m, dtype=n.dtype, device=n.device)
    q = eye - 2.0 * w.unsqueeze(-1) * w.unsqueeze(-2) / _dot(w, w)[:, None, None]
    return q[:, :, : m - 1]


def principal_curvatures(g: torch.Tensor, hess: torch.Tensor) -> torch.Tensor:
    """Principal curvatures, sorted ``k1 >= k2 >= ...``: shape ``(N, m - 1)``.

    Eigenvalues of the shape operator ``P H P / |g|`` on the tangent space (i.e. of
    ``T^T H T / |g|`` for an orthonormal tangent basis ``T``).  For ``m = 3``:
    ``(N, 2)``.

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import autodiff_hessian, principal_curvatures
    >>> sphere = lambda x: x.norm(dim=-1) - 0.5              # radius 0.5
    >>> g, hess = autodiff_hessian(sphere, torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.3, 0.4]]))
    >>> principal_curvatures(g, hess).round(decimals=4)       # k1 >= k2, both 1/r
    tensor([[2., 2.],
            [2., 2.]])
    """
    _check(g, hess)
    g64, h64 = g.to(torch.float64), hess.to(torch.float64)
    t = tangent_basis(g64)
    s = t.transpose(1, 2) @ h64 @ t / _dot(g64, g64).sqrt()[:, None, None]
    s = 0.5 * (s + s.transpose(1, 2))
    ev = torch.linalg.eigvalsh(s)
    return ev.flip(-1).to(g.dtype)


def normals(g: torch.Tensor) -> torch.Tensor:
    """Unit normals ``g / |g|``, ``(N, m)`` (zero gradients give NaN).

    Examples
    --------
    >>> import torch
    >>> from hnf_cli.operators import normals
    >>> normals(torch.tensor([[3.0, 0.0, 4.0], [0.0, -2.0, 0.0]]))
    tensor([[ 0.6000,  0.0000,  0.8000],
            [ 0.0000, -1.0000,  0.0000]])
    """
    return g / _dot(g, g).sqrt().unsqueeze(-1)
