"""Differential operators for (hybrid) neural fields.

Every operator is a plain function ``(field, points, *, options) -> tensor`` where
``field`` is any callable mapping float points ``(M, m)`` to ``(M,)`` or ``(M, 1)``
values and ``points`` is ``(N, m)``.  The dispatchers :func:`gradient` and
:func:`curvature` (:mod:`~hnf_cli.operators.dispatch`) are the entry points the CLI uses;
they chunk through :func:`~hnf_cli.operators.engine.run_chunked`. The registry of
operator names, labels and length parameters is :mod:`~hnf_cli.methods`.
"""

from __future__ import annotations

from hnf_cli.methods import CURVATURE_METHODS, GRADIENT_METHODS, METHODS
from hnf_cli.operators.baselines import (
    autodiff_gradient,
    autodiff_hessian,
    finite_difference_gradient,
    finite_difference_hessian,
    gaussian_autodiff_gradient,
    stochastic_finite_difference_gradient,
)
from hnf_cli.operators.curvature import (
    gaussian_curvature,
    laplacian,
    mean_curvature,
    normals,
    principal_curvatures,
)
from hnf_cli.operators.dispatch import CURVATURE_QUANTITIES, curvature, gradient
from hnf_cli.operators.engine import check_points, chunk_size, run_chunked
from hnf_cli.operators.polyfit import (
    Derivatives,
    polyfit_derivatives,
    polyfit_gradient,
    polyfit_hessian,
    polyfit_jacobian,
)
from hnf_cli.operators.sampling import SAMPLERS, make_sampler

__all__ = [
    "CURVATURE_METHODS",
    "CURVATURE_QUANTITIES",
    "Derivatives",
    "GRADIENT_METHODS",
    "METHODS",
    "SAMPLERS",
    "autodiff_gradient",
    "autodiff_hessian",
    "check_points",
    "chunk_size",
    "curvature",
    "finite_difference_gradient",
    "finite_difference_hessian",
    "gaussian_autodiff_gradient",
    "gaussian_curvature",
    "gradient",
    "laplacian",
    "make_sampler",
    "mean_curvature",
    "normals",
    "polyfit_derivatives",
    "polyfit_gradient",
    "polyfit_hessian",
    "polyfit_jacobian",
    "principal_curvatures",
    "stochastic_finite_difference_gradient",
    "run_chunked",
]
