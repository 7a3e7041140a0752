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

from hnf_cli.evaluation.metrics import curvature_metrics, normal_metrics
from hnf_cli.fields.checkpoint import Checkpoint
from hnf_cli.io.points import check_in_domain
from hnf_cli.methods import (
    MESH_CURVATURE_METHODS,
    METHODS,
    NORMAL_METHODS,
    OperatorOptions,
    default_length,
    parse_methods,
)
from hnf_cli.operators import curvature as curvature_operator
from hnf_cli.operators import gradient

__all__ = ["MESH_CURVATURE_METHODS", "NORMAL_METHODS", "GroundTruthInField", "MethodSettings", "evaluate_curvature",
           "evaluate_methods", "evaluate_normals", "ground_truth_in_field", "markdown_table", "normal_gradient",
           "parse_methods", "settings_dict"]

Progress = Callable[[int], object]

LENGTHS: dict[str, tuple[str, bool]] = {
    "polyfit_sigma": ("polyfit", False), "gad_sigma": ("gad", False), "fd_h": ("fd", False), "sfd_h": ("sfd", False),
    "curvature_sigma": ("polyfit", True), "curvature_h": ("fd", True)}
"""The length settings of :class:`MethodSettings`: (method whose default it takes, curvature?)."""


@dataclass(frozen=True)
class MethodSettings:
    """Parameters of every operator in one evaluation (lengths in the normalised frame)."""

    polyfit_sigma: float = METHODS["polyfit"].default
    gad_sigma: float = METHODS["gad"].default
    fd_h: float = METHODS["fd"].default
    sfd_h: float = METHODS["sfd"].default
    curvature_sigma: float = METHODS["polyfit"].curvature_default
    curvature_h: float = METHODS["fd"].curvature_default
    k: int | None = None
    """Samples of polyfit and GAD; None: each fit's default (:data:`~hnf_cli.methods.FIT_SAMPLES`)."""
    sampler: str | None = None
    degree: int = 1
    seed: int = 0
    chunk: int | None = None
    lengths_from: dict[str, str] | None = None
    """How each length was chosen (``polyfit_sigma`` -> ``"given"``, ``"finest cell x N (cell c)"``,
    ``"fixed default"``), set by :meth:`on_field`; None: not recorded."""

    @staticmethod
    def on_field(field: Any, lengths: dict[str, float | None], **others: Any) -> MethodSettings:
        """Settings whose ``lengths`` (names of :data:`LENGTHS`) left at None get their default on
        ``field`` (:func:`~hnf_cli.methods.default_length`), with ``lengths_from`` saying how."""
        values, how = {}, {}
        for name, value in lengths.items():
            method, curvature = LENGTHS[name]
            if value is None:
                values[name], how[name] = default_length(method, field, curvature)
            else:
                values[name], how[name] = value, "given"
        return MethodSettings(**values, **others, lengths_from=how)

    def value(self, method: str, target: str = "normals") -> float | None:
        """The length parameter that ``method`` uses for ``target``."""
        if target == "curvature":
            return self.curvature_sigma if method == "polyfit" else self.curvature_h
        base = METHODS[method].base if method in METHODS else method  # sfd256: SFD's step
        return {"polyfit": self.polyfit_sigma, "gad": self.gad_sigma, "fd": self.fd_h, "sfd": self.sfd_h}.get(base)

    def operator_options(self, method: str, target: str = "normals", value: float | None = None) -> OperatorOptions:
        """The options of one ``method`` (a name of :data:`NORMAL_METHODS`) for ``target``, with
        length ``value`` (default: this method's length in these settings)."""
        entry = METHODS[method]
        value = self.value(method, target) if value is None else value
        lengths = {entry.parameter: value} if entry.parameter is not None else {}
        options = OperatorOptions(method=entry.base, samples=entry.samples, k=self.k, sampler=self.sampler,
                                  degree=self.degree, seed=self.seed, chunk=self.chunk, **lengths)
        return options.resolved("quadratic" if target == "curvature" and entry.base == "polyfit" else None)

    def samples(self, method: str, target: str = "normals") -> dict[str, Any]:
        """``{"sampler", "k"}`` that ``method`` uses for ``target`` (empty when it draws none)."""
        options = self.operator_options(method, target)
        return {"sampler": options.sampler, "k": options.k} if options.method in ("polyfit", "gad") else {}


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
    options = settings.operator_options(method, value=value)
    return gradient(field, points, **options.gradient_options(), progress=progress)


def evaluate_normals(field: Callable, truth: GroundTruthInField, method: str, value: float | None,
                     settings: MethodSettings, progress: Progress | None = None) -> dict[str, Any]:
    """Normal metrics (l2, ang_deg, aa1, aa2, ...) and seconds of one operator."""
    start = time.perf_counter()
    grad = normal_gradient(field, truth.points, method, value, settings, progress)
    seconds = time.perf_counter() - start
    metrics = normal_metrics(grad.detach().double().cpu().numpy(), truth.normals)
    native = {}
    if method == "native":  # which stencil and step the field's framework used
        from hnf_cli.length_scales import native_gradient

        native = {"native_gradient": native_gradient(field).to_dict()}
    return {"method": method, "target": "normals", "parameter": METHODS[method].parameter, "value": value,
            **settings.samples(method), **metrics, **native, "seconds": seconds}


def evaluate_curvature(field: Callable, truth: GroundTruthInField, method: str, value: float,
                       settings: MethodSettings, progress: Progress | None = None) -> dict[str, Any]:
    """Mean-curvature RRE metrics and seconds of the FD or polynomial-fit operator."""
    start = time.perf_counter()
    options = settings.operator_options(method, "curvature", value)
    values, _ = curvature_operator(field, truth.points, "mean", **options.curvature_options(), progress=progress)
    seconds = time.perf_counter() - start
    metrics = curvature_metrics(values.detach().double().cpu().numpy(), truth.mean_curvature)
    return {"method": method, "target": "curvature", "parameter": METHODS[method].parameter, "value": value,
            **settings.samples(method, "curvature"), **metrics, "seconds": seconds}


def evaluate_methods(field: Callable, truth: GroundTruthInField, methods: list[str], settings: MethodSettings,
                     curvature_methods: list[str] | None = None,
                     progress: Callable[[str, int], object] | None = None) -> list[dict[str, Any]]:
    """One row per (target, method): normals for ``methods``, mean curvature for
    ``curvature_methods`` (default: those of FD and polyfit among ``methods``)."""
    if curvature_methods is None:
        curvature_methods = [m for m in methods if m in MESH_CURVATURE_METHODS]
    rows = []
    for method in methods:
        cb = (lambda n, m=method: progress(f"normals {m}", n)) if progress else None
        rows.append(evaluate_normals(field, truth, method, settings.value(method), settings, cb))
    for method in curvature_methods:
        cb = (lambda n, m=method: progress(f"curvature {m}", n)) if progress else None
        rows.append(evaluate_curvature(field, truth, method, settings.value(method, "curvature"), settings, cb))
    return rows


def settings_dict(settings: MethodSettings) -> dict[str, Any]:
    """The settings as JSON / HDF5 values; an unset k or sampler is each fit's default (the rows
    say which); ``sigma_from`` / ``h_from``: how polyfit's sigma and FD's h were chosen."""
    out = {k: ("default" if v is None and k in ("k", "sampler") else "none" if v is None else v)
           for k, v in asdict(settings).items() if k != "lengths_from" or v is not None}
    if settings.lengths_from:
        out["sigma_from"] = settings.lengths_from.get("polyfit_sigma", "none")
        out["h_from"] = settings.lengths_from.get("fd_h", "none")
    return out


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
