"""Data of fine-tuning (the ``hnf finetune`` job, :mod:`hnf_cli.training.finetune`): the pool of
points drawn from the frozen field M's own surface, M's target values and gradients on it, and
the selection set that judges the ensemble's members.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.evaluation.metrics import normal_metrics
from hnf_cli.geometry.level_set import sample_zero_level_set
from hnf_cli.geometry.sdf_samples import NEAR_SURFACE_STD, mix_counts
from hnf_cli.operators import autodiff_gradient, finite_difference_gradient, polyfit_gradient

if TYPE_CHECKING:
    from hnf_cli.training.finetune import FinetuneConfig

__all__ = ["TARGETS", "SelectionSet", "ad_normal_error", "compute_targets", "finetune_pool", "selection_set"]

TARGETS: tuple[str, ...] = ("polyfit", "fd")
"""Operators that can supply the target gradients ``g_hat``."""

_FORWARD_CHUNK = 2**15


def positive_int(value: Any, name: str) -> None:
    """Raise HnfUsageError unless ``value`` is an integer >= 1 (``name``: the option's name)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise HnfUsageError(f"--{name.replace('_', '-')} must be a positive integer, got {value!r}")


# --------------------------------------------------------------------------- data


def field_dim(field_m: Callable, default: int = 3) -> int:
    config = getattr(field_m, "config", None)
    return int(getattr(config, "dim", default))


_LEVEL_SET_CHUNK = 2**14
_CHUNK_SEED_STRIDE = 104729


def level_set_points(field_m: Callable, count: int, dim: int, seed: int,
                      device: str | torch.device) -> torch.Tensor:
    """``count`` points on M's zero level set, found in rounds of at most 2^14 points
    (one :func:`sample_zero_level_set` call each, with its own seed), so that a large
    pool never runs into that function's cap on candidate batches."""
    parts = []
    for i, start in enumerate(range(0, count, _LEVEL_SET_CHUNK)):
        n = min(_LEVEL_SET_CHUNK, count - start)
        parts.append(sample_zero_level_set(field_m, n, dim=dim, seed=seed + _CHUNK_SEED_STRIDE * i,
                                           device=device).float())
    return torch.cat(parts)


def finetune_pool(field_m: Callable[[torch.Tensor], torch.Tensor], count: int, seed: int = 0,
                  device: str | torch.device = "cpu", *, dim: int | None = None) -> torch.Tensor:
    """Fine-tuning points drawn "as in training" from M's own surface.

    Parameters
    ----------
    field_m
        The (frozen) pre-trained field, normalised frame.
    count
        Number of points.
    seed
        Seeds the level-set search, the noise and the uniform points.
    device
        Device of the returned points.
    dim
        Spatial dimension (default: ``field_m.config.dim``, else 3).

    Returns
    -------
    torch.Tensor
        ``(count, dim)`` float32, in the mix of
        :func:`~hnf_cli.geometry.sdf_samples.mix_counts`: the first 1/2 on M's zero
        level set; the next 3/8 are the first of those points plus N(0, 0.01^2) noise
        (clamped to the cube; reusing them saves ~40% of the level-set search, the
        pool's main cost); the last 1/8 uniform in [-1, 1]^dim.
    """
    positive_int(count, "pool_size")
    dim = field_dim(field_m) if dim is None else dim
    on, near, uniform = mix_counts(count)
    surface = level_set_points(field_m, max(on, 1), dim, seed, device)
    gen = torch.Generator().manual_seed(seed + 1)
    noise = torch.randn(near, dim, generator=gen) * NEAR_SURFACE_STD
    near_pts = (surface[:near] + noise.to(surface.device)).clamp(-1, 1)
    uni = (torch.rand(uniform, dim, generator=gen) * 2 - 1).to(surface.device)
    return torch.cat([surface[:on], near_pts, uni]).to(device)


@torch.no_grad()
def _values(field_m: Callable, points: torch.Tensor) -> torch.Tensor:
    return torch.cat([field_m(points[i:i + _FORWARD_CHUNK]).reshape(-1)
                      for i in range(0, len(points), _FORWARD_CHUNK)])


def compute_targets(field_m: Callable[[torch.Tensor], torch.Tensor], points: torch.Tensor, *,
                    target: str = "polyfit", value: float, k: int = 64, sampler: str = "shared",
                    seed: int = 0, progress: Callable[[int], object] | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Targets of the fine-tuning loss, computed once (M is frozen).

    Parameters
    ----------
    field_m
        The frozen pre-trained field M.
    points
        ``(P, m)`` pool points.
    target
        ``polyfit`` (linear fit, width ``value`` = sigma, ``k`` samples from ``sampler``)
        or ``fd`` (central differences, step ``value`` = h; ``k``/``sampler`` unused).
    seed
        Seed of the fit's sampler.
    progress
        Called with the number of finished points (per chunk of the operator).

    Returns
    -------
    tuple of torch.Tensor
        ``values`` ``(P,)`` = M(x) and ``gradients`` ``(P, m)`` = g_hat(x), detached.
    """
    if target == "polyfit":
        grads = polyfit_gradient(field_m, points, sigma=value, k=k, sampler=sampler, seed=seed, progress=progress)
    elif target == "fd":
        grads = finite_difference_gradient(field_m, points, h=value, progress=progress)
    else:
        raise HnfUsageError(f"unknown fine-tuning target {target!r}; choose one of: {', '.join(TARGETS)}")
    return _values(field_m, points).detach(), grads.detach()


# ---------------------------------------------------------------------- selection


@dataclass
class SelectionSet:
    """Points and normals that members are judged on (normalised frame)."""

    points: torch.Tensor
    """``(N, m)`` points on the field's device."""
    normals: np.ndarray
    """``(N, m)`` reference normals."""
    criterion: str
    """``mesh`` (ground truth given) or ``polyfit-agreement`` (M's own smoothed normals)."""
    seconds: float = 0.0
    """Time spent building it."""


def selection_set(field_m: Callable[[torch.Tensor], torch.Tensor], config: FinetuneConfig,
                  reference: Any = None, device: str | torch.device = "cpu") -> SelectionSet:
    """The points and normals that judge the members.

    With ``reference`` (an object with ``.points``, normalised torch ``(N, m)``, and
    ``.normals`` ``(N, m)``, e.g. :class:`~hnf_cli.evaluation.evaluate.GroundTruthInField`)
    the criterion is ``mesh``. Otherwise ``config.holdout`` points on M's zero level set
    (a seed different from the pool's) with M's polynomial-fit normals (Sobol sampler,
    ``config.judge_k`` samples, sigma ``config.judge``): ``polyfit-agreement``.
    """
    start = time.perf_counter()
    if reference is not None:
        points = torch.as_tensor(reference.points).float().to(device)
        normals = reference.normals
        normals = normals.detach().cpu().numpy() if isinstance(normals, torch.Tensor) else np.asarray(normals)
        if points.ndim != 2 or normals.shape != tuple(points.shape) or len(points) == 0:
            raise HnfUsageError(f"reference points {tuple(points.shape)} and normals {normals.shape} must be "
                                "matching non-empty (N, m) arrays")
        return SelectionSet(points, normals.astype(np.float64), "mesh", time.perf_counter() - start)
    points = level_set_points(field_m, config.holdout, field_dim(field_m), config.seed + 7919, device)
    judge = polyfit_gradient(field_m, points, sigma=config.judge, k=config.judge_k, sampler="sobol",
                             seed=config.seed)
    return SelectionSet(points, judge.double().cpu().numpy(), "polyfit-agreement", time.perf_counter() - start)


def ad_normal_error(field_f: Callable[[torch.Tensor], torch.Tensor], selection: SelectionSet,
                    limit: int | None = None) -> dict[str, Any]:
    """Normal metrics (``ang_deg``, ``aa1``, ``aa2``, ``l2``, ...) of the AD gradient of
    ``field_f`` on the (first ``limit``) selection points."""
    points = selection.points if limit is None else selection.points[:limit]
    grad = autodiff_gradient(field_f, points)
    return normal_metrics(grad.detach().double().cpu().numpy(), selection.normals[:len(points)])
