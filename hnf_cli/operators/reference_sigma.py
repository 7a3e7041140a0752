"""Choosing the fit's sigma against the data a field was fitted to (``--sigma auto --reference``).

The field's own evaluations cannot tell the best sigma (``docs/choosing-sigma.md``); a
reference can, even a noisy one, because its error does not depend on sigma: the sigma at
which the fit agrees best with the reference is, on average, the one at which it agrees best
with the truth. The reference is a point cloud (with or without normals) or a mesh (then its
face normals and cotangent mean curvature) in the field's normalised frame:

1. a subsample of :attr:`ReferenceSearch.points` reference points is kept where the field is
   near zero (``|f| <= outlier_factor x median |f|``: scan outliers and parts the field did
   not fit are dropped) and projected onto the zero level set by Newton steps;
2. reference normals missing from the file are estimated by PCA over each point's
   :attr:`ReferenceSearch.neighbours` nearest reference points (unoriented: angles are
   compared up to sign);
3. along the sigma ladder the fit (the operator's own samples, one seed for all sigma) gives
   normals (or mean curvature) at the projected points; the criterion is the trimmed mean
   of the angles to the reference normals (of the relative curvature errors), dropping the
   largest :attr:`ReferenceSearch.trim` share for a point cloud (robust to its outliers), none
   for a mesh (its normals are exact: the plain mean, the statistic the error is judged by);
4. the ladder's minimum is refined by a parabola in log sigma. For curvature without a
   reference curvature (a point cloud) the normals' choice is scaled by
   :data:`CURVATURE_FROM_NORMALS`, measured on the calibration shapes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfError, HnfUsageError

__all__ = ["CURVATURE_FROM_NORMALS", "ReferenceChoice", "ReferenceSearch", "select_sigma_from_reference"]

Field = Callable[[torch.Tensor], torch.Tensor]

CURVATURE_FROM_NORMALS = 2.6
"""Curvature sigma over normals sigma where a point-cloud reference gives no curvature: the
geometric mean of the ground-truth oracle's curvature sigma over its normals sigma on the four
calibration shapes (box 1.16, bumpy sphere 2.40, capsule 4.31, thin torus 3.72;
``make bench-sigma-reference-calibration``, 2026-12-20). The ratio varies 4x between shapes, so
a curvature sigma scaled from a point cloud is rough; a mesh reference gives curvature itself."""


LADDER_ENDS = {"normals": (2e-3, 4e-2), "curvature": (4e-3, 8e-2)}
EXACT_TRIM = 0.0
CLOUD_TRIM = 0.5


@dataclass(frozen=True)
class ReferenceSearch:
    """Settings of the reference criterion (lengths in the field's normalised frame)."""

    target: str = "normals"
    """``normals`` or ``curvature``."""
    low: float | None = None
    high: float | None = None
    steps: int = 13
    """Geometric ladder of ``steps`` sigma values from ``low`` to ``high``; None: 0.002-0.04 for
    normals, 0.004-0.08 for curvature (the oracle's best curvature sigma reached 0.05 on the
    calibration shapes: 1.2-4.3x the normals' one)."""
    points: int = 2048
    """Reference points the fit is evaluated at."""
    neighbours: int = 16
    """Nearest reference points of the PCA normal (a point cloud without normals)."""
    trim: float | None = None
    """Share of the largest errors left out of the criterion's mean; None: :data:`EXACT_TRIM` for
    a mesh or an analytic shape (whose normals are exact: the plain mean, the oracle's own
    statistic), :data:`CLOUD_TRIM` for a point cloud (robust to its outliers and noise)."""
    outlier_factor: float = 5.0
    """Reference points with |f| above this many times the median |f| are dropped."""
    k: int | None = None
    sampler: str | None = None
    degree: int = 1
    seed: int = 0

    def ladder(self) -> list[float]:
        low, high = LADDER_ENDS[self.target]
        return [float(s) for s in np.geomspace(self.low or low, self.high or high, self.steps)]

    def validated(self) -> ReferenceSearch:
        if self.target not in ("normals", "curvature"):
            raise HnfUsageError(f"the reference criterion's target must be normals or curvature, got {self.target!r}")
        low, high = (self.low or LADDER_ENDS[self.target][0]), (self.high or LADDER_ENDS[self.target][1])
        if not (0 < low < high) or self.steps < 3:
            raise HnfUsageError("the sigma ladder needs 0 < low < high and at least 3 steps")
        if not (self.trim is None or 0 <= self.trim < 0.9) or self.neighbours < 5 or self.points < 16:
            raise HnfUsageError("trim must be in [0, 0.9), neighbours >= 5 and points >= 16")
        return self


@dataclass
class ReferenceChoice:
    """The chosen sigma and how it was chosen (JSON-ready through :meth:`report`)."""

    sigma: float
    target: str
    ladder: list[float]
    criterion: list[float]
    criterion_name: str
    rule: str
    """``reference`` (the curve's minimum) or ``scaled normals`` (curvature from a point cloud)."""
    reference: dict[str, Any]
    """What the reference was: ``path``, ``sha256``, ``kind``, ``normals`` (file / pca / mesh)."""
    points_used: int
    points_dropped: int
    at_ladder_end: bool
    seconds: float = 0.0
    warnings: list[str] = field(default_factory=list)
    cached: bool = False

    @property
    def midpoints(self) -> list[float]:
        """The sigma of each criterion value (the ladder; as :class:`~hnf_cli.operators.bandwidth.SigmaChoice`)."""
        return self.ladder

    def report(self) -> dict[str, Any]:
        out = asdict(self)
        out.pop("cached")
        out["curve"] = [{"sigma": s, "criterion": c} for s, c in zip(out.pop("ladder"), out.pop("criterion"))]
        return out


def pca_normals(cloud: np.ndarray, at: np.ndarray, neighbours: int, iterations: int = 4) -> np.ndarray:
    """Unit normals (unoriented) at ``at`` (N, 3) from each point's ``neighbours`` nearest points
    of ``cloud`` (M, 3): the least-variance direction of a weighted PCA whose weights favour
    near neighbours and, iteration by iteration, those close to the plane through the point
    (so that at an edge the plane of the point's own side wins over the average of both)."""
    from scipy.spatial import cKDTree

    count = min(neighbours, len(cloud))
    _, index = cKDTree(cloud).query(at, k=count)
    local = cloud[index]  # (N, k, 3)
    squared = ((local - at[:, None]) ** 2).sum(-1)
    nearness = np.exp(-squared / (np.median(squared, axis=1, keepdims=True) + 1e-12))
    weights = nearness
    for _ in range(iterations):
        centre = (weights[..., None] * local).sum(1) / weights.sum(1, keepdims=True)
        offsets = local - centre[:, None]
        _, vectors = np.linalg.eigh(np.einsum("nk,nki,nkj->nij", weights, offsets, offsets))
        normal = vectors[:, :, 0]
        residual = ((local - at[:, None]) * normal[:, None]).sum(-1)
        scale = 1.4826 * np.median(np.abs(residual), axis=1, keepdims=True) + 1e-9
        weights = nearness * np.exp(-(residual / (2 * scale)) ** 2)
    return normal


def _project(field: Field, points: torch.Tensor) -> torch.Tensor:
    from hnf_cli.geometry.level_set import project_to_zero_level_set

    return project_to_zero_level_set(field, points, iterations=8)


def _values(field: Field, points: torch.Tensor, sigma: float, s: ReferenceSearch) -> torch.Tensor:
    from hnf_cli.operators.dispatch import curvature, gradient

    with torch.no_grad():
        if s.target == "normals":
            g = gradient(field, points, "polyfit", sigma=sigma, k=s.k, sampler=s.sampler, seed=s.seed,
                         degree=s.degree)
            return torch.nn.functional.normalize(g.double(), dim=-1)
        h, _ = curvature(field, points, "mean", "polyfit", sigma=sigma, k=s.k, sampler=s.sampler, seed=s.seed)
        return h.double()


def _trimmed_mean(errors: np.ndarray, trim: float) -> float:
    keep = max(1, int(math.ceil(len(errors) * (1 - trim))))
    return float(np.sort(errors)[:keep].mean())


def _refined(ladder: list[float], curve: list[float]) -> tuple[float, bool]:
    """The curve's minimum, refined by a parabola through it and its neighbours in log sigma."""
    i = int(np.nanargmin(curve))
    if i == 0 or i == len(curve) - 1:
        return ladder[i], True
    x = np.log(ladder[i - 1:i + 2])
    a, b, _ = np.polyfit(x, curve[i - 1:i + 2], 2)
    if a <= 0:
        return ladder[i], False
    return float(np.exp(np.clip(-b / (2 * a), x[0], x[2]))), False


def select_sigma_from_reference(field: Field, points: torch.Tensor, normals: np.ndarray | None = None,
                                mean_curvature: np.ndarray | None = None, *, search: ReferenceSearch | None = None,
                                reference: dict[str, Any] | None = None,
                                normals_sigma: float | None = None) -> ReferenceChoice:
    """Choose sigma by agreement with a reference (see the module doc).

    Parameters
    ----------
    field
        The field in its normalised frame, ``(N, 3) -> (N,)``.
    points
        ``(M, 3)`` reference points in the normalised frame (float32, on the field's device).
    normals, mean_curvature
        ``(M, 3)`` reference normals (any orientation) and ``(M,)`` mean curvature in the
        normalised frame's units, or None where the reference has none.
    normals_sigma
        For curvature without ``mean_curvature``: the normals' choice to scale (chosen here when None).
    """
    s = (search or ReferenceSearch()).validated()
    started = time.perf_counter()
    reference = dict(reference or {})
    cloud = points.detach().double().cpu().numpy()
    generator = np.random.default_rng(s.seed)
    take = generator.choice(len(cloud), size=min(s.points, len(cloud)), replace=False)
    take.sort()
    if s.target == "curvature" and mean_curvature is None:
        base = normals_sigma if normals_sigma is not None else select_sigma_from_reference(
            field, points, normals, None, search=ReferenceSearch(**{**asdict(s), "target": "normals"}),
            reference=reference).sigma
        sigma = base * CURVATURE_FROM_NORMALS
        return ReferenceChoice(sigma=sigma, target="curvature", ladder=[], criterion=[],
                               criterion_name="-", rule="scaled normals", reference=reference,
                               points_used=0, points_dropped=0, at_ladder_end=False,
                               seconds=time.perf_counter() - started,
                               warnings=[f"the reference has no curvature: sigma = {CURVATURE_FROM_NORMALS:g} x the "
                                         f"normals' choice {base:.4g}"])
    device = points.device
    subset = torch.from_numpy(cloud[take]).float().to(device)
    with torch.no_grad():
        distance = field(subset).detach().abs().double().cpu().numpy().reshape(-1)
    threshold = s.outlier_factor * float(np.median(distance)) + 1e-6
    near = distance <= threshold
    projected = _project(field, subset[torch.from_numpy(near).to(device)])
    with torch.no_grad():
        converged = (field(projected).abs() < 1e-3).cpu().numpy().reshape(-1)
    kept = np.flatnonzero(near)[converged]
    if len(kept) < 16:
        raise HnfError(f"only {len(kept)} of {len(take)} reference points lie on the field's surface; is the "
                       "reference in the field's frame (the mesh it was trained on, in the same units)?")
    at = projected[torch.from_numpy(converged).to(device)]
    if s.target == "normals":
        if normals is None:
            truth = pca_normals(cloud, cloud[take[kept]], s.neighbours)
            reference["normals"] = f"PCA of {s.neighbours} neighbours (robustly reweighted)"
        else:
            truth = np.asarray(normals, dtype=np.float64)[take[kept]]
            truth = truth / np.linalg.norm(truth, axis=1, keepdims=True).clip(1e-12)
    else:
        truth = np.asarray(mean_curvature, dtype=np.float64)[take[kept]]
    exact = reference.get("kind") in ("mesh", "training mesh", "analytic shape")
    trim = s.trim if s.trim is not None else (EXACT_TRIM if exact else CLOUD_TRIM)
    reference["trim"] = trim
    ladder = s.ladder()
    curve = []
    for sigma in ladder:
        values = _values(field, at, sigma, s).cpu().numpy()
        if s.target == "normals":
            cos = np.abs((values * truth).sum(axis=1)).clip(0, 1)
            errors = np.degrees(np.arccos(cos))
        else:
            errors = np.abs(values - truth) / np.maximum(np.abs(truth), 1e-6)
        curve.append(_trimmed_mean(errors[np.isfinite(errors)], trim) if np.isfinite(errors).any() else math.inf)
    sigma, at_end = _refined(ladder, curve)
    warnings = [f"the best sigma is at the ladder's end ({sigma:.4g}); the reference may not resolve it"] if at_end \
        else []
    if s.target == "normals" and normals is None:
        warnings.append("the reference has no normals, so they were estimated from its points; on noisy clouds this "
                        "choice is unreliable (measured on four calibration shapes: 1.0-2.6x the best sigma's "
                        "normal error for a dense cloud, 1.0-8.8x for a sparse one; docs/choosing-sigma.md); pass "
                        "a mesh or a point cloud with normals")
    name = ("trimmed mean angle (deg) to the reference normals" if s.target == "normals"
            else "trimmed mean relative error to the reference mean curvature")
    return ReferenceChoice(sigma=sigma, target=s.target, ladder=ladder, criterion=curve, criterion_name=name,
                           rule="reference", reference=reference, points_used=int(len(kept)),
                           points_dropped=int(len(take) - len(kept)), at_ladder_end=at_end,
                           seconds=time.perf_counter() - started, warnings=warnings)


def cached_select_sigma_from_reference(field: Field, field_sha256: str | None, points: torch.Tensor,
                                       normals: np.ndarray | None, mean_curvature: np.ndarray | None, *,
                                       search: ReferenceSearch, reference: dict[str, Any]) -> ReferenceChoice:
    """:func:`select_sigma_from_reference`, cached per field, reference and settings under the
    sigma cache (:func:`hnf_cli.operators.bandwidth.sigma_cache_dir`); no cache without the
    field's sha256."""
    import hashlib
    import json

    from hnf_cli.io.atomic import atomic_output
    from hnf_cli.operators.bandwidth import sigma_cache_dir

    if field_sha256 is None:
        return select_sigma_from_reference(field, points, normals, mean_curvature, search=search, reference=reference)
    key_data = {"field": field_sha256, "reference": reference, "search": asdict(search), "version": 1}
    key = hashlib.sha256(json.dumps(key_data, sort_keys=True, default=str).encode()).hexdigest()[:32]
    path = sigma_cache_dir() / f"reference-{key}.json"
    try:
        data = json.loads(path.read_text())
        return ReferenceChoice(**data, cached=True)
    except (OSError, ValueError, TypeError):
        pass
    choice = select_sigma_from_reference(field, points, normals, mean_curvature, search=search, reference=reference)
    data = asdict(choice)
    data.pop("cached")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(path, force=True) as tmp:
            tmp.write_text(json.dumps(data))
    except OSError:
        pass  # a read-only cache: the choice stands, uncached
    return choice
