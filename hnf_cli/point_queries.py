"""Apply an operator to a checkpoint's field at query points (the work behind
``hnf normals`` and ``hnf curvature``).

Frames: the field lives in the normalised frame x_n = (x - center) * scale, where
sigma and h are given (as in the paper). Query points come in and results go out in
the source (mesh) frame: normals are unchanged by the isotropic map, signed distance
divides by ``scale``, curvatures (1/length) and Laplacian/Hessian of the SDF multiply by
``scale`` (Gaussian curvature by ``scale**2``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.checkpoint import Checkpoint
from hnf_cli.geometry.level_set import sample_zero_level_set
from hnf_cli.io.points import check_in_domain, read_points
from hnf_cli.methods import MIN_LENGTH, OperatorOptions, check_degree, check_length
from hnf_cli.operators import CURVATURE_METHODS, CURVATURE_QUANTITIES, GRADIENT_METHODS, curvature, gradient
from hnf_cli.operators.engine import run_chunked
from hnf_cli.operators.sampling import check_sampler

__all__ = ["MIN_LENGTH", "OperatorOptions", "check_length", "check_options", "compute_curvature",
           "compute_normals", "query_points", "resolved_options", "to_source_frame"]

Progress = Callable[[int], object]

# Power of the normalisation scale that converts each quantity to the source frame.
QUANTITY_SCALE_POWER = {"mean": 1, "gaussian": 2, "laplacian": 1, "principal": 1, "hessian": 1}
QUANTITY_DATASET = {"mean": "mean_curvature", "gaussian": "gaussian_curvature", "laplacian": "laplacian",
                    "principal": "principal_curvatures", "hessian": "hessian"}


def query_points(checkpoint: Checkpoint, *, points_path: str | Path | None, n: int | None, seed: int,
                 device: torch.device) -> tuple[torch.Tensor, str]:
    """Query points in the normalised frame (N, m) float32 and a description of their origin.

    From a file (source frame; refused when outside the field's domain) or ``n`` points on
    the field's zero level set.
    """
    dim = checkpoint.config.dim
    if points_path is not None:
        source = np.asarray(read_points(points_path, dim=dim), dtype=np.float64)
        normalized = (source - np.asarray(checkpoint.center)) * checkpoint.scale
        check_in_domain(normalized)
        return torch.from_numpy(normalized).float().to(device), f"file {points_path}"
    if n is None or n <= 0:
        raise HnfUsageError(f"--n must be a positive number of points, got {n}")
    pts = sample_zero_level_set(checkpoint.field, n, dim=dim, seed=seed, device=device)
    return pts, "zero level set"


def resolved_options(opts: OperatorOptions, quantity: str | None = None) -> OperatorOptions:
    """``opts`` with the sampler and k of the fit that computes ``quantity`` (a curvature: the
    quadratic fit; normals: the method's and degree's) filled in where not given, as reports
    and output files record them."""
    return opts.resolved("quadratic" if quantity is not None and opts.method == "polyfit" else None)


def check_options(opts: OperatorOptions, *, quantity: str | None = None) -> None:
    """Refuse unknown methods and bad values before any work starts."""
    methods = GRADIENT_METHODS if quantity is None else CURVATURE_METHODS
    if opts.method not in methods:
        raise HnfUsageError(f"unknown method {opts.method!r}; choose one of {', '.join(sorted(methods))}")
    if quantity is not None and quantity not in CURVATURE_QUANTITIES:
        raise HnfUsageError(f"unknown quantity {quantity!r}; choose one of {', '.join(CURVATURE_QUANTITIES)}")
    if opts.sigma is not None:  # None: the default on the field (methods.with_default_lengths)
        check_length("--sigma", opts.sigma)
    if opts.sigma_mode not in ("fixed", "auto", "adaptive"):
        raise HnfUsageError(f"--sigma mode must be a number, auto or adaptive, got {opts.sigma_mode!r}")
    if opts.sigma_mode == "adaptive" and opts.method != "polyfit":
        raise HnfUsageError(f"--sigma adaptive needs --method polyfit, got {opts.method}")
    if opts.reference is not None and opts.sigma_mode != "auto":
        raise HnfUsageError("--reference chooses sigma: give it with --sigma auto")
    if opts.h is not None:
        check_length("--h", opts.h)
    if opts.sampler is not None:
        check_sampler(opts.sampler)  # also when the method ignores it: a typo must not pass silently
    check_degree(opts.degree)
    if opts.samples < 1:
        raise HnfUsageError(f"--samples must be positive, got {opts.samples}")
    if opts.chunk is not None and opts.chunk < 1:
        raise HnfUsageError(f"--chunk must be positive, got {opts.chunk}")
    if opts.max_memory_mb is not None and not (opts.max_memory_mb > 0 and math.isfinite(opts.max_memory_mb)):
        raise HnfUsageError(f"--max-memory must be a positive number of MB, got {opts.max_memory_mb}")


def field_values(field: torch.nn.Module, points: torch.Tensor, chunk: int = 2**16) -> torch.Tensor:
    """Field values (N,) at points, chunked, without autograd."""
    with torch.no_grad():
        return run_chunked(lambda q, start: field(q), points, chunk=chunk)


def _fit_with_uncertainty(field: torch.nn.Module, points: torch.Tensor, opts: OperatorOptions, degree: int,
                          sigma: torch.Tensor | None, progress: Progress | None, first_index: int = 0,
                          curvature: bool = False) -> Any:
    from hnf_cli.operators.polyfit_stats import polyfit_with_uncertainty

    fixed = opts.lengths(curvature=curvature)[0]  # opts.sigma, else (not resolved on a field) the fixed default
    return polyfit_with_uncertainty(field, points, sigma=fixed if sigma is None else sigma, k=opts.k,
                                    sampler=opts.sampler, seed=opts.seed, degree=degree, chunk=opts.chunk,
                                    max_memory_mb=opts.max_memory_mb, progress=progress, first_index=first_index)


def compute_normals(field: torch.nn.Module, points: torch.Tensor, opts: OperatorOptions,
                    progress: Progress | None = None, sigma: torch.Tensor | None = None,
                    first_index: int = 0) -> dict[str, torch.Tensor]:
    """Gradient (N, m), unit normals and field values at ``points`` (normalised frame).

    With the polynomial fit also ``normal_uncertainty_deg`` (N,) from the fit's residuals
    (:mod:`hnf_cli.operators.polyfit_stats`); ``sigma`` (N,) gives each point its own sigma.
    ``first_index``: global index of ``points[0]`` when they are a block of a larger set.
    """
    check_options(opts)
    extra: dict[str, torch.Tensor] = {}
    if opts.method == "polyfit":
        fit = _fit_with_uncertainty(field, points, opts, opts.degree, sigma, progress, first_index)
        grad = fit.gradient
        extra["normal_uncertainty_deg"] = fit.normal_uncertainty_deg
    else:
        grad = gradient(field, points, **opts.gradient_options(), progress=progress, first_index=first_index)
    if sigma is not None:
        extra["sigma"] = sigma
    return {"gradient": grad, "normals": torch.nn.functional.normalize(grad, dim=-1),
            "sdf": field_values(field, points), **extra}


def compute_curvature(field: torch.nn.Module, points: torch.Tensor, quantity: str, opts: OperatorOptions,
                      progress: Progress | None = None, sigma: torch.Tensor | None = None,
                    first_index: int = 0) -> dict[str, torch.Tensor]:
    """A curvature quantity, the gradient of the same fit, normals and field values.

    With the polynomial fit also ``normal_uncertainty_deg`` and (3-D) ``mean_curvature_uncertainty``
    (N,); ``sigma`` (N,) gives each point its own sigma; ``first_index`` as for
    :func:`compute_normals`.
    """
    from hnf_cli.operators.dispatch import curvature_quantity

    check_options(opts, quantity=quantity)
    extra: dict[str, torch.Tensor] = {}
    if opts.method == "polyfit":
        fit = _fit_with_uncertainty(field, points, opts, 2, sigma, progress, first_index, curvature=True)
        grad = fit.gradient
        values = curvature_quantity(quantity, grad, fit.hessian)
        extra["normal_uncertainty_deg"] = fit.normal_uncertainty_deg
        if fit.mean_curvature_uncertainty is not None:
            extra["mean_curvature_uncertainty"] = fit.mean_curvature_uncertainty
    else:
        values, grad = curvature(field, points, quantity, **opts.curvature_options(), progress=progress,
                                 first_index=first_index)
    if sigma is not None:
        extra["sigma"] = sigma
    return {quantity: values, "gradient": grad, "normals": torch.nn.functional.normalize(grad, dim=-1),
            "sdf": field_values(field, points), **extra}


def to_source_frame(checkpoint: Checkpoint, points: torch.Tensor, results: dict[str, torch.Tensor],
                    quantity: str | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Points and output datasets in the source frame, as float64 numpy arrays."""
    scale = checkpoint.scale
    pts = points.detach().double().cpu().numpy() / scale + np.asarray(checkpoint.center)
    out: dict[str, np.ndarray] = {}
    if quantity is not None:
        value = results[quantity].detach().double().cpu().numpy() * scale ** QUANTITY_SCALE_POWER[quantity]
        if quantity == "hessian":
            value = value.reshape(len(value), -1)  # row-major H_00, H_01, ...
        out[QUANTITY_DATASET[quantity]] = value
    out["normals"] = results["normals"].detach().double().cpu().numpy()
    out["sdf"] = results["sdf"].detach().double().cpu().numpy() / scale
    # the fit's own error estimates; a per-point sigma stays in the normalised frame, as --sigma
    for name, power in (("normal_uncertainty_deg", 0), ("mean_curvature_uncertainty", 1), ("sigma", 0)):
        if name in results and (name != "mean_curvature_uncertainty" or quantity == "mean"):
            out[name] = results[name].detach().double().cpu().numpy() * scale**power
    return pts, out


def analytic_accuracy(checkpoint: Checkpoint, points: torch.Tensor, results: dict[str, torch.Tensor],
                      quantity: str | None = None) -> dict[str, Any] | None:
    """Errors against the exact normals (and mean curvature) when the field was trained
    on an analytic shape; None otherwise. Evaluated at the query points, whose level set
    of the exact SDF has the exact normal and curvature used here."""
    from hnf_cli.evaluation.metrics import curvature_metrics, normal_metrics
    from hnf_cli.geometry.shapes import make_shape

    if checkpoint.source.get("kind") != "analytic":
        return None
    shape = make_shape(checkpoint.source["shape"], **checkpoint.source.get("params", {}))
    x = points.detach().double().cpu()
    with np.errstate(all="ignore"):
        exact = shape.normals(x).numpy()
    # the exact normal is undefined where the SDF has no gradient (a sphere's centre, a torus's
    # core circle); such query points are legitimate but have no reference to compare with
    defined = np.isfinite(exact).all(axis=1) & (np.linalg.norm(exact, axis=1) > 0.5)
    accuracy: dict[str, Any] = {"reference": f"exact {shape.name}"}
    if not defined.all():
        accuracy["points_without_exact_normal"] = int((~defined).sum())
    if not defined.any():
        return accuracy
    accuracy["normals"] = normal_metrics(results["normals"].detach().double().cpu().numpy()[defined],
                                         exact[defined])
    if quantity == "mean" and x.shape[1] == 3:
        with np.errstate(all="ignore"):
            exact_h = shape.mean_curvature(x).numpy()
        ok = defined & np.isfinite(exact_h)
        if ok.any():
            accuracy["mean_curvature"] = curvature_metrics(results["mean"].detach().double().cpu().numpy()[ok],
                                                           exact_h[ok])
    return accuracy


def gradient_norm_stats(grad: torch.Tensor) -> dict[str, float]:
    """Statistics of |grad| (1 for a true SDF): mean, std, min, max, and non-finite count."""
    norm = grad.detach().double().norm(dim=-1)
    finite = norm[torch.isfinite(norm)]
    if len(finite) == 0:
        return {"mean": float("nan"), "std": float("nan"), "min": float("nan"), "max": float("nan"),
                "non_finite": int(len(norm))}
    return {"mean": float(finite.mean()), "std": float(finite.std()) if len(finite) > 1 else 0.0,
            "min": float(finite.min()), "max": float(finite.max()), "non_finite": int(len(norm) - len(finite))}
