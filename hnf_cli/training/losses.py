"""Training losses: SDF regression, gradient matching (fine-tuning) and eikonal terms.

Small pure functions in the style of torchmetrics' functional API: each takes the
field (any callable mapping points ``(N, m)`` to values ``(N,)`` or ``(N, 1)``) and
tensors, and returns scalar tensors that stay attached to the field's parameters, so
``loss.backward()`` trains the field.  Nothing here keeps state or touches an optimiser.

Losses on autodiff gradients (:func:`gradient_matching_loss`, :func:`eikonal_loss`) take
the gradient from the field's ``value_and_gradient`` where it has one (hnf fields: the
spatial gradient in closed form, equal to autograd's to float32 rounding), so their
backward is a first-order one that ``torch.compile`` can take; any other callable is
differentiated by autograd with ``create_graph=True`` (a double backward).
:func:`fd_eikonal_loss` uses central differences instead (Neuralangelo's variant): 2m extra
forward evaluations and a plain backward.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from hnf_cli.errors import HnfUsageError

Field = Callable[[torch.Tensor], torch.Tensor]

__all__ = ["eikonal_loss", "eikonal_term", "fd_eikonal_loss", "gradient_matching_loss", "sdf_mse",
           "values_and_gradient"]

_NORM_FLOOR = 1e-12  # keeps sqrt differentiable at a zero gradient


def _scalar_values(y: torch.Tensor, n: int) -> torch.Tensor:
    if not isinstance(y, torch.Tensor):
        raise HnfUsageError(f"the field must return a torch.Tensor, got {type(y).__name__}")
    if not (y.ndim == 1 or (y.ndim == 2 and y.shape[1] == 1)) or y.shape[0] != n:
        raise HnfUsageError(f"expected a scalar field returning ({n},) or ({n}, 1) values, got {tuple(y.shape)}")
    return y.reshape(n)


def _check_points(points: torch.Tensor) -> None:
    if not isinstance(points, torch.Tensor) or points.ndim != 2 or not points.is_floating_point():
        shape = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
        raise HnfUsageError(f"points must be a floating tensor of shape (N, m), got {shape}")


def _ad_values_and_gradient(field: Field, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Values ``(N,)`` and AD gradient ``(N, m)``, both differentiable w.r.t. the field."""
    _check_points(points)
    x = points.detach().requires_grad_(True)
    with torch.enable_grad():
        y = _scalar_values(field(x), x.shape[0])
        (grad,) = torch.autograd.grad(y.sum(), x, create_graph=True)
    return y, grad


def values_and_gradient(field: Field, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Values ``(N,)`` and spatial gradient ``(N, m)`` at ``points``, both differentiable
    with respect to the field's parameters.

    Through ``field.value_and_gradient`` when the field has one (closed form: a loss on the
    gradient then needs a first-order backward only, and a compiled field compiles it);
    otherwise by autograd with ``create_graph=True`` (double backward). The points are
    treated as constants either way.

    >>> import torch
    >>> from hnf_cli.fields import FieldConfig, HybridField
    >>> field = HybridField(FieldConfig(levels=4, log2_table_size=10, max_res=64))
    >>> x = torch.rand(8, 3) * 2 - 1
    >>> values, grad = values_and_gradient(field, x)
    >>> ad = values_and_gradient(lambda p: field(p), x)[1]   # a plain callable: autograd
    >>> bool(torch.allclose(grad, ad, atol=1e-6)), grad.requires_grad
    (True, True)
    """
    closed_form = getattr(field, "value_and_gradient", None)
    if closed_form is None:
        return _ad_values_and_gradient(field, points)
    _check_points(points)
    with torch.enable_grad():
        values, grad = closed_form(points.detach())
    values = _scalar_values(values, points.shape[0])
    if grad.shape != points.shape:
        raise HnfUsageError(f"expected a scalar field's gradient of shape {tuple(points.shape)}, "
                            f"got {tuple(grad.shape)}")
    return values, grad


def eikonal_term(grad: torch.Tensor) -> torch.Tensor:
    """``mean (||grad|| - 1)^2`` of gradients ``(N, m)`` (0 for an exact SDF's)."""
    return torch.mean((_safe_norm(grad) - 1.0) ** 2)


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    return v.pow(2).sum(-1).clamp_min(_NORM_FLOOR).sqrt()


def sdf_mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error of predicted signed distances.

    Parameters
    ----------
    pred
        ``(N,)`` (or ``(N, 1)``) field values.
    target
        ``(N,)`` reference signed distances.

    Returns
    -------
    torch.Tensor
        Scalar ``mean (pred - target)^2``.
    """
    return torch.mean((pred.reshape(target.shape) - target) ** 2)


def gradient_matching_loss(field: Field, points: torch.Tensor, target_values: torch.Tensor,
                           target_gradients: torch.Tensor, lam: float, value_weights: torch.Tensor | None = None
                           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The fine-tuning loss of the paper (eq. 3), averaged over a batch.

    ``L = mean_x |F(x) - M(x)|^2 + lam * mean_x ||grad_AD F(x) - g_hat(x)||^2``

    Parameters
    ----------
    field
        The trained field ``F``.
    points
        ``(N, m)`` batch points ``x``.
    target_values
        ``(N,)`` values ``M(x)`` of the frozen field (detached).
    target_gradients
        ``(N, m)`` smoothed gradients ``g_hat(x)`` of the frozen field (polynomial fit
        or finite differences; detached).
    lam
        Weight of the gradient term.
    value_weights
        Optional ``(N,)`` per-point weights of the value term (mean of
        ``w * |F - M|^2``); None: all 1, the paper's loss.

    Returns
    -------
    tuple of torch.Tensor
        ``(total, value_term, gradient_term)``, scalars; ``total`` is differentiable
        w.r.t. the field's parameters (through :func:`values_and_gradient`: a first-order
        backward for hnf fields, a double backward otherwise), the two terms are the
        unweighted means (attached too; detach them for logging).
    """
    values, grad = values_and_gradient(field, points)
    if target_gradients.shape != grad.shape:
        raise HnfUsageError(f"target gradients must have shape {tuple(grad.shape)}, "
                            f"got {tuple(target_gradients.shape)}")
    residual = (values - target_values.reshape(values.shape).to(values.dtype)) ** 2
    value_term = torch.mean(residual if value_weights is None else residual * value_weights.reshape(values.shape))
    gradient_term = torch.mean((grad - target_gradients.to(grad.dtype)).pow(2).sum(-1))
    return value_term + lam * gradient_term, value_term, gradient_term


def eikonal_loss(field: Field, points: torch.Tensor) -> torch.Tensor:
    """Eikonal regulariser on autodiff gradients.

    Parameters
    ----------
    field
        Scalar field.
    points
        ``(N, m)`` points.

    Returns
    -------
    torch.Tensor
        Scalar ``mean (||grad_AD F(x)|| - 1)^2`` (0 for an exact SDF), differentiable
        w.r.t. the field's parameters (see :func:`values_and_gradient`).
    """
    return eikonal_term(values_and_gradient(field, points)[1])


def fd_eikonal_loss(field: Field, points: torch.Tensor, h: float) -> torch.Tensor:
    """Eikonal regulariser on central-difference gradients (Neuralangelo style).

    Parameters
    ----------
    field
        Scalar field.
    points
        ``(N, m)`` points.
    h
        Step of the central differences (length units, > 0).

    Returns
    -------
    torch.Tensor
        Scalar ``mean (||grad_FD F(x)|| - 1)^2`` with
        ``grad_FD,i = (F(x + h e_i) - F(x - h e_i)) / (2h)``: one forward call on the
        ``2 m N`` shifted points, differentiable w.r.t. the field's parameters by a
        plain backward (no double backward).
    """
    _check_points(points)
    if not (isinstance(h, (int, float)) and math.isfinite(h) and h > 0):
        raise HnfUsageError(f"the finite-difference step h must be > 0, got {h!r}")
    n, m = points.shape
    eye = h * torch.eye(m, dtype=points.dtype, device=points.device)
    steps = torch.cat([eye, -eye], 0)  # (2m, m)
    x = (points.detach().unsqueeze(1) + steps).reshape(n * 2 * m, m)
    with torch.enable_grad():
        y = _scalar_values(field(x), n * 2 * m).reshape(n, 2 * m)
    grad = (y[:, :m] - y[:, m:]) / (2 * h)
    return torch.mean((_safe_norm(grad) - 1.0) ** 2)
