"""Sphere tracing of a field's zero level set in its normalised frame.

Bounded by the field's cube [-1, 1]^3, with a step scale below 1 (a neural SDF is not exactly a
distance) and a safeguarded secant / false-position refinement of every hit to ``|f| <= tolerance``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from hnf_cli.errors import HnfUsageError

Field = Callable[[torch.Tensor], torch.Tensor]
Progress = Callable[[int], object]


# --------------------------------------------------------------------------- sphere tracing


@dataclass
class TraceResult:
    """Result of :func:`sphere_trace` for N rays (tensors on the rays' device).

    Attributes
    ----------
    hit : torch.Tensor, shape (N,), bool
        Whether the ray reached the zero level set inside the cube.
    t : torch.Tensor, shape (N,), float
        Distance along the ray to the hit (units of the traced frame); NaN on misses.
    points : torch.Tensor, shape (N, 3)
        Hit points (NaN on misses).
    sdf : torch.Tensor, shape (N,)
        Field value at the hit points (NaN on misses): ``|sdf| <= tolerance`` when converged.
    steps : torch.Tensor, shape (N,), int
        Field evaluations spent on each ray (tracing and refinement).
    converged : torch.Tensor, shape (N,), bool
        Hits whose refinement reached ``|sdf| <= tolerance`` (grazing near-misses may not).
    tolerance : float
        The refinement tolerance that was asked for.
    """

    hit: torch.Tensor
    t: torch.Tensor
    points: torch.Tensor
    sdf: torch.Tensor
    steps: torch.Tensor
    converged: torch.Tensor
    tolerance: float

    def stats(self) -> dict[str, Any]:
        hits = int(self.hit.sum())
        sdf = self.sdf[self.hit].abs()
        return {"rays": int(self.hit.numel()), "hits": hits,
                "unconverged_hits": int((self.hit & ~self.converged).sum()),
                "max_abs_sdf_at_hits": float(sdf.max()) if hits else float("nan"),
                "mean_steps": float(self.steps.float().mean()) if self.steps.numel() else 0.0,
                "tolerance": self.tolerance}


def ray_box(origins: torch.Tensor, directions: torch.Tensor, bound: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances ``(N,)`` of rays through the cube [-bound, bound]^3 (slab method).

    ``t_near`` is clamped at 0 (an eye inside the cube starts there); a ray that misses the
    cube gets ``t_near > t_far``.
    """
    safe = torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    inv = 1.0 / safe
    t0 = (-bound - origins) * inv
    t1 = (bound - origins) * inv
    t_near = torch.minimum(t0, t1).amax(dim=1).clamp_min(0.0)
    t_far = torch.maximum(t0, t1).amin(dim=1)
    return t_near, t_far


def _evaluate(field: Field, points: torch.Tensor, bound: float) -> torch.Tensor:
    value = field(points.clamp(-bound, bound))
    return value.reshape(-1).to(points.dtype)


@torch.no_grad()
def sphere_trace(field: Field, origins: torch.Tensor, directions: torch.Tensor, *, step_scale: float = 0.9,
                 hit_tolerance: float = 1e-3, tolerance: float = 1e-5, max_steps: int = 256,
                 refine_steps: int = 16, min_step: float = 1e-5, bound: float = 1.0, chunk: int = 2**16,
                 progress: Progress | None = None) -> TraceResult:
    """Sphere tracing of a field's zero level set, refined to the surface.

    Each ray marches ``t <- t + step_scale * max(f, min_step / step_scale)`` from where it
    enters the cube [-bound, bound]^3 until ``f < hit_tolerance`` (a hit) or it leaves the
    cube or runs out of ``max_steps`` (a miss).  Only the rays still marching are
    evaluated.  Each hit is then refined along its ray by at most ``refine_steps`` secant
    steps, switching to false position (Illinois variant) once a sign change brackets
    the root, until ``|f| <= tolerance``.

    Parameters
    ----------
    field : callable
        Maps points ``(M, 3)`` to values ``(M,)`` (a signed distance, negative inside).
    origins, directions : torch.Tensor, shape (N, 3)
        Rays in the field's frame; unit directions.
    step_scale : float
        Fraction of ``f`` stepped each time (< 1: a neural SDF over-estimates distance in places).
    hit_tolerance, tolerance : float
        Distance (field units) that stops the march, and the target ``|f|`` of the refinement.
    max_steps, refine_steps : int
        Field evaluations per ray for the march and for the refinement.
    min_step : float
        Smallest step, so rays that graze the surface still advance.
    bound : float
        Half-width of the cube the field is defined on.
    chunk : int
        Rays traced together (memory).
    progress : callable, optional
        Called after each chunk with the number of rays done.

    Returns
    -------
    TraceResult
    """
    if not 0 < step_scale <= 1:
        raise HnfUsageError(f"step_scale must lie in (0, 1], got {step_scale}")
    if not (0 < tolerance <= hit_tolerance):
        raise HnfUsageError(f"need 0 < tolerance <= hit_tolerance, got {tolerance} and {hit_tolerance}")
    if origins.shape != directions.shape or origins.ndim != 2 or origins.shape[1] != 3:
        raise HnfUsageError(f"rays need origins and directions of shape (N, 3), got {tuple(origins.shape)} "
                            f"and {tuple(directions.shape)}")
    if chunk < 1:
        raise HnfUsageError(f"chunk must be positive, got {chunk}")
    n = origins.shape[0]
    hit = torch.zeros(n, dtype=torch.bool, device=origins.device)
    conv = torch.zeros_like(hit)
    t_out = torch.full((n,), float("nan"), dtype=origins.dtype, device=origins.device)
    sdf_out = torch.full_like(t_out, float("nan"))
    steps_out = torch.zeros(n, dtype=torch.int32, device=origins.device)
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        h, t, f, s, c = _trace_chunk(field, origins[start:stop], directions[start:stop], step_scale,
                                     hit_tolerance, tolerance, max_steps, refine_steps, min_step, bound)
        hit[start:stop], t_out[start:stop], sdf_out[start:stop], steps_out[start:stop], conv[start:stop] = h, t, f, s, c
        if progress is not None:
            progress(stop)
    points = origins + t_out[:, None] * directions
    return TraceResult(hit=hit, t=t_out, points=points, sdf=sdf_out, steps=steps_out, converged=conv,
                       tolerance=tolerance)


def _trace_chunk(field, o, d, step_scale, hit_tol, tol, max_steps, refine_steps, min_step, bound):
    n = o.shape[0]
    t_near, t_far = ray_box(o, d, bound)
    t = t_near.clone()
    t_prev = t.clone()
    f_prev = torch.full_like(t, float("inf"))
    f_hit = torch.full_like(t, float("nan"))
    hit = torch.zeros(n, dtype=torch.bool, device=o.device)
    steps = torch.zeros(n, dtype=torch.int32, device=o.device)
    idx = torch.nonzero(t_near < t_far).squeeze(1)
    for _ in range(max_steps):
        if idx.numel() == 0:
            break
        ti = t[idx]
        f = _evaluate(field, o[idx] + ti[:, None] * d[idx], bound)
        steps[idx] += 1
        is_hit = f < hit_tol
        hit[idx[is_hit]] = True
        f_hit[idx[is_hit]] = f[is_hit]
        rest = idx[~is_hit]
        f_rest = f[~is_hit]
        t_prev[rest] = ti[~is_hit]
        f_prev[rest] = f_rest
        t_next = ti[~is_hit] + step_scale * f_rest.clamp_min(min_step / step_scale)
        t[rest] = t_next
        idx = rest[t_next <= t_far[rest]]  # NaN values fail this test: a miss
    # ---- refinement of the hits along their rays
    hi = torch.nonzero(hit).squeeze(1)
    converged = torch.zeros_like(hit)
    if hi.numel() == 0:
        return hit, torch.full_like(t, float("nan")), f_hit, steps, converged
    oo, dd, lo_t, hi_t = o[hi], d[hi], t_near[hi], t_far[hi]
    a, fa = t_prev[hi], f_prev[hi]
    b, fb = t[hi], f_hit[hi]
    ga, gb = fa.clone(), fb.clone()  # working values of false position (Illinois halves them)
    last = torch.zeros_like(a, dtype=torch.int8)  # +1: b moved last, -1: a moved last (bracketed)
    best_t, best_f = b.clone(), fb.clone()  # the sample with the smallest |f| so far
    # entering the cube inside the surface (no outside sample): the hit is the cube face
    clipped = (fb < 0) & ~torch.isfinite(fa)
    for _ in range(refine_steps):
        sel = torch.nonzero((best_f.abs() > tol) & ~clipped).squeeze(1)
        if sel.numel() == 0:
            break
        sa, sb, sfa, sfb, sga, sgb = a[sel], b[sel], fa[sel], fb[sel], ga[sel], gb[sel]
        bracket = (sfb < 0) & (sfa > 0) & torch.isfinite(sfa)
        denom = sgb - sga
        secant = sb - sgb * (sb - sa) / denom
        ok = torch.isfinite(secant) & (denom < 0)
        t_new = torch.where(ok, secant, sb + sfb)  # fallback assumes slope -1 (a true distance)
        # unbracketed steps stay close to the last point; bracketed ones stay inside the bracket
        reach = 8 * hit_tol
        t_new = torch.where(bracket, t_new, torch.minimum(torch.maximum(t_new, sb - reach), sb + reach))
        inside = (t_new > torch.minimum(sa, sb)) & (t_new < torch.maximum(sa, sb))
        t_new = torch.where(bracket & ~inside, 0.5 * (sa + sb), t_new)
        t_new = torch.minimum(torch.maximum(t_new, lo_t[sel]), hi_t[sel])
        fn = _evaluate(field, oo[sel] + t_new[:, None] * dd[sel], bound)
        steps[hi[sel]] += 1
        better = fn.abs() < best_f[sel].abs()
        best_t[sel[better]], best_f[sel[better]] = t_new[better], fn[better]
        lst = last[sel]
        # bracketed (a outside, b inside): replace the endpoint of the same sign; Illinois:
        # halve the working value of the other endpoint when it stays twice in a row
        neg = bracket & (fn < 0)
        pos = bracket & ~(fn < 0)
        na, nfa, nga = sa.clone(), sfa.clone(), sga.clone()
        nb, nfb, ngb = sb.clone(), sfb.clone(), sgb.clone()
        nlst = lst.clone()
        nb[neg], nfb[neg], ngb[neg] = t_new[neg], fn[neg], fn[neg]
        nga[neg & (lst == 1)] *= 0.5
        nlst[neg] = 1
        na[pos], nfa[pos], nga[pos] = t_new[pos], fn[pos], fn[pos]
        ngb[pos & (lst == -1)] *= 0.5
        nlst[pos] = -1
        # unbracketed: plain secant on the two latest points (a sign change makes a bracket)
        free = ~bracket
        na[free], nfa[free], nga[free] = sb[free], sfb[free], sfb[free]
        nb[free], nfb[free], ngb[free] = t_new[free], fn[free], fn[free]
        nlst[free] = 0
        a[sel], fa[sel], ga[sel], b[sel], fb[sel], gb[sel], last[sel] = na, nfa, nga, nb, nfb, ngb, nlst
    t_all = torch.full_like(t, float("nan"))
    t_all[hi] = best_t
    f_hit[hi] = best_f
    converged[hi] = (best_f.abs() <= tol) | clipped
    return hit, t_all, f_hit, steps, converged
