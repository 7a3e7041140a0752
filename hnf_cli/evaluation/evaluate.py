"""Accuracy of each operator against a mesh's ground truth (the ``hnf evaluate`` job).

Everything is computed in the field's normalised frame: ground-truth points are mapped
with x_n = (x - center) * scale, normals are unchanged, and mean curvature becomes
H_n = H_mesh / scale (so RRE's max(|k|, 1) floor refers to the normalised shape, as in
the paper, whose meshes live in [-1, 1]^3).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.evaluation.metrics import curvature_metrics, normal_metrics
from hnf_cli.fields.checkpoint import Checkpoint
from hnf_cli.io.points import check_in_domain
from hnf_cli.operators import curvature as curvature_operator
from hnf_cli.operators import gradient

Progress = Callable[[int], object]

NORMAL_METHODS = ("ad", "fd", "gad", "sfd", "sfd256", "polyfit")
"""Normal operators ``evaluate`` knows; ``sfd256`` is SFD averaged over 256 directions."""
CURVATURE_METHODS = ("fd", "polyfit")
"""Mean-curvature operators compared (AD curvature is ~0 on ReLU hybrid fields)."""
PARAMETER = {"ad": None, "fd": "h", "gad": "sigma", "sfd": "h", "sfd256": "h", "polyfit": "sigma"}
"""The length parameter of each method (normalised frame)."""


@dataclass(frozen=True)
class MethodSettings:
    """Parameters of every operator in one evaluation (lengths in the normalised frame)."""

    polyfit_sigma: float = 1e-2
    gad_sigma: float = 5e-3
    fd_h: float = 2 / 128
    sfd_h: float = 2 / 128
    curvature_sigma: float = 1e-2
    curvature_h: float = 2 / 64
    k: int = 256
    sampler: str = "iid"
    degree: int = 1
    seed: int = 0
    chunk: int | None = None

    def value(self, method: str, target: str = "normals") -> float | None:
        """The length parameter that ``method`` uses for ``target``."""
        if target == "curvature":
            return self.curvature_sigma if method == "polyfit" else self.curvature_h
        return {"polyfit": self.polyfit_sigma, "gad": self.gad_sigma, "fd": self.fd_h, "sfd": self.sfd_h,
                "sfd256": self.sfd_h}.get(method)


def parse_methods(text: str, allowed: tuple[str, ...] = NORMAL_METHODS) -> list[str]:
    """``"ad,fd,polyfit"`` -> ``["ad", "fd", "polyfit"]``; refuses unknown names."""
    methods = [m.strip().lower() for m in text.split(",") if m.strip()]
    unknown = [m for m in methods if m not in allowed]
    if unknown or not methods:
        raise HnfUsageError(f"unknown method(s) {', '.join(unknown) or '(none given)'}; "
                            f"choose from {', '.join(allowed)}")
    return list(dict.fromkeys(methods))


@dataclass
class GroundTruthInField:
    """Ground truth mapped to the field's normalised frame."""

    points: torch.Tensor  # (N, 3) float32 on the field's device
    normals: np.ndarray  # (N, 3)
    mean_curvature: np.ndarray  # (N,)


def ground_truth_in_field(checkpoint: Checkpoint, ground_truth: dict[str, np.ndarray],
                          device: torch.device | str = "cpu") -> GroundTruthInField:
    """Map mesh-frame ground truth (``mesh_ground_truth`` output) to the field's frame."""
    pts = (np.asarray(ground_truth["points"], dtype=np.float64) - np.asarray(checkpoint.center)) * checkpoint.scale
    check_in_domain(pts)
    return GroundTruthInField(torch.from_numpy(pts).float().to(device), np.asarray(ground_truth["normals"]),
                              np.asarray(ground_truth["mean_curvature"]) / checkpoint.scale)


def normal_gradient(field: Callable, points: torch.Tensor, method: str, value: float | None,
                    settings: MethodSettings, progress: Progress | None = None) -> torch.Tensor:
    """Gradient (N, 3) by one of :data:`NORMAL_METHODS` with length parameter ``value``."""
    base = "sfd" if method == "sfd256" else method
    kwargs: dict[str, Any] = {"k": settings.k, "sampler": settings.sampler, "seed": settings.seed,
                              "degree": settings.degree, "chunk": settings.chunk, "progress": progress,
                              "samples": 256 if method == "sfd256" else 1}
    if PARAMETER[method] == "sigma":
        kwargs["sigma"] = value
    elif PARAMETER[method] == "h":
        kwargs["h"] = value
    return gradient(field, points, base, **kwargs)


def evaluate_normals(field: Callable, truth: GroundTruthInField, method: str, value: float | None,
                     settings: MethodSettings, progress: Progress | None = None) -> dict[str, Any]:
    """Normal metrics (l2, ang_deg, aa1, aa2, ...) and seconds of one operator."""
    start = time.perf_counter()
    grad = normal_gradient(field, truth.points, method, value, settings, progress)
    seconds = time.perf_counter() - start
    metrics = normal_metrics(grad.detach().double().cpu().numpy(), truth.normals)
    return {"method": method, "target": "normals", "parameter": PARAMETER[method], "value": value,
            **metrics, "seconds": seconds}


def evaluate_curvature(field: Callable, truth: GroundTruthInField, method: str, value: float,
                       settings: MethodSettings, progress: Progress | None = None) -> dict[str, Any]:
    """Mean-curvature RRE metrics and seconds of the FD or polynomial-fit operator."""
    start = time.perf_counter()
    kwargs: dict[str, Any] = {"sigma": value} if method == "polyfit" else {"h": value}
    values, _ = curvature_operator(field, truth.points, "mean", method, k=settings.k, sampler=settings.sampler,
                                   seed=settings.seed, chunk=settings.chunk, progress=progress, **kwargs)
    seconds = time.perf_counter() - start
    metrics = curvature_metrics(values.detach().double().cpu().numpy(), truth.mean_curvature)
    return {"method": method, "target": "curvature", "parameter": PARAMETER[method], "value": value,
            **metrics, "seconds": seconds}


def evaluate_methods(field: Callable, truth: GroundTruthInField, methods: list[str], settings: MethodSettings,
                     curvature_methods: list[str] | None = None,
                     progress: Callable[[str, int], object] | None = None) -> list[dict[str, Any]]:
    """One row per (target, method): normals for ``methods``, mean curvature for
    ``curvature_methods`` (default: those of FD and polyfit among ``methods``)."""
    if curvature_methods is None:
        curvature_methods = [m for m in methods if m in CURVATURE_METHODS]
    rows = []
    for method in methods:
        cb = (lambda n, m=method: progress(f"normals {m}", n)) if progress else None
        rows.append(evaluate_normals(field, truth, method, settings.value(method), settings, cb))
    for method in curvature_methods:
        cb = (lambda n, m=method: progress(f"curvature {m}", n)) if progress else None
        rows.append(evaluate_curvature(field, truth, method, settings.value(method, "curvature"), settings, cb))
    return rows


def settings_dict(settings: MethodSettings) -> dict[str, Any]:
    return {k: ("none" if v is None else v) for k, v in asdict(settings).items()}


def markdown_table(rows: list[dict[str, Any]], title: str = "") -> str:
    """Rows of :func:`evaluate_methods` as a Markdown table."""
    lines = [f"### {title}", ""] if title else []
    lines += ["| target | method | parameter | L2 | Ang (deg) | AA@1 (%) | AA@2 (%) | RRE (mean) | seconds |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        param = "-" if r["value"] is None else f"{r['parameter']} = {r['value']:.4g}"
        if r["target"] == "normals":
            cells = [f"{r['l2']:.4f}", f"{r['ang_deg']:.3f}", f"{r['aa1']:.1f}", f"{r['aa2']:.1f}", "-"]
        else:
            cells = ["-", "-", "-", "-", f"{r['rre_mean']:.4f}"]
        lines.append(f"| {r['target']} | {r['method']} | {param} | " + " | ".join(cells) + f" | {r['seconds']:.2f} |")
    return "\n".join(lines) + "\n"
