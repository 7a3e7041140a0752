"""Points on a field's zero level set, found by projecting random points onto it."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from hnf_cli.errors import HnfError


def project_to_zero_level_set(field: Callable[[torch.Tensor], torch.Tensor], points: torch.Tensor,
                              iterations: int = 8) -> torch.Tensor:
    """Newton steps x <- x - f(x) grad f / |grad f|^2 (autodiff gradient).

    The noisy autodiff gradient only sets the step direction; the step length comes
    from f, so a few steps bring |f| to ~1e-6 from the thin band the points start in.
    """
    x = points.detach().clone()
    for _ in range(iterations):
        x.requires_grad_(True)
        value = field(x)
        (grad,) = torch.autograd.grad(value.sum(), x)
        with torch.no_grad():
            step = value / grad.pow(2).sum(-1).clamp_min(1e-12)
            x = (x - step.unsqueeze(-1) * grad).clamp(-1, 1)
    return x.detach()


MIN_YIELD = 1e-3
"""Smallest fraction of uniform candidates that must reach the surface before
:func:`sample_zero_level_set` gives up."""


def sample_zero_level_set(field: Callable[[torch.Tensor], torch.Tensor], count: int, *, dim: int = 3,
                          seed: int = 0, device: str | torch.device = "cpu", band: float = 0.02,
                          tolerance: float = 1e-4, batch: int = 2**16) -> torch.Tensor:
    """``count`` points (count, dim) with |f| < ``tolerance`` in the normalised frame.

    Uniform candidates in [-1, 1]^dim are kept when |f| < ``band``, projected with
    :func:`project_to_zero_level_set`, and kept when they converged. Deterministic for a
    given ``seed``; raises HnfError if the field has no zero crossing (nothing found in
    the first 20 batches) or one too small to give ``count`` points from candidates
    yielding less than :data:`MIN_YIELD`.
    """
    generator = torch.Generator().manual_seed(seed)
    found: list[torch.Tensor] = []
    have = 0
    tries = 0
    # real surfaces yield 1-4% of the candidates (the bunny 3.9%); the cap only stops a
    # search whose surface is a speck
    max_tries = max(20, math.ceil(count / (MIN_YIELD * batch)))
    while have < count:
        tries += 1
        if tries > max_tries or (tries > 20 and have == 0):
            raise HnfError(f"found only {have} of {count} points on the field's zero level set; "
                           "is this a signed distance field with a surface inside [-1, 1]^3?")
        cand = (torch.rand(batch, dim, generator=generator) * 2 - 1).to(device)
        with torch.no_grad():
            near = cand[field(cand).abs() < band]
        if len(near) == 0:
            continue
        proj = project_to_zero_level_set(field, near)
        with torch.no_grad():
            ok = (field(proj).abs() < tolerance) & (proj.abs() < 1).all(-1)
        found.append(proj[ok])
        have += int(ok.sum())
    return torch.cat(found)[:count]
