"""The ``hnf evaluate`` and ``hnf sweep-sigma`` jobs: operators against a mesh's ground truth."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.jobs.common import (
    BYTES_PER_VOXEL,
    SILENT,
    Reporter,
    add_work,
    check_memory,
    check_seed,
    compile_report,
    operator_work,
    prepare_mesh_job,
    require_positive,
)
from hnf_cli.methods import (
    FRAMEWORK_METHODS,
    MESH_CURVATURE_METHODS,
    METHODS,
    NORMAL_METHODS,
    PAPER_SAMPLES,
    fit_samples,
)


@dataclass
class EvaluationReport:
    """What :func:`evaluate_checkpoint` measured and wrote."""

    json_path: Path
    markdown_path: Path
    rows: list[dict[str, Any]]
    """One row per (target, method): metrics (normals: l2, ang_deg, aa1, aa2; curvature: rre_*) and seconds."""
    surface: dict[str, Any] | None
    """Chamfer distance and F-score of the marching-cubes surface (None with ``surface=False``)."""
    eval_points: int
    report: dict[str, Any]
    """The JSON report (also written to ``json_path``)."""


def _names(methods: str | Sequence[str], allowed: tuple[str, ...]) -> list[str]:
    from hnf_cli.methods import parse_methods

    return parse_methods(methods if isinstance(methods, str) else ",".join(methods), allowed)


def evaluate_checkpoint(checkpoint: str | Path, mesh: str | Path, *,
                        methods: str | Sequence[str] = NORMAL_METHODS,
                        curvature_methods: str | Sequence[str] = MESH_CURVATURE_METHODS,
                        sigma: float | None = None, gad_sigma: float | None = None, h: float | None = None,
                        sfd_h: float | None = None, curvature_sigma: float | None = None,
                        curvature_h: float | None = None, k: int | None = None,
                        sampler: str | None = None,
                        degree: int = 1, eval_points: int = 2**18, surface: bool = True, mc_resolution: int = 256,
                        fscore_tau: float = 0.005, output: Path | None = None, chunk: int | None = None,
                        seed: int = 0, device: str = "cpu", compile_field: bool | None = None, force: bool = False,
                        reporter: Reporter = SILENT, source: Any = None) -> EvaluationReport:
    """Accuracy of each normal (and mean-curvature) operator against ``mesh``'s ground truth, with timings.

    Lengths are in the field's normalised frame; each one not given (None) is its default on
    the field (:func:`hnf_cli.methods.default_length`), recorded in ``settings.lengths_from``.
    Writes the JSON report to ``output`` (default CKPT-eval.json) and a Markdown table beside it.
    """
    from hnf_cli.evaluation.evaluate import MethodSettings, evaluate_methods, markdown_table, settings_dict
    from hnf_cli.evaluation.sweep import SIGMA_GRID
    from hnf_cli.io.atomic import atomic_output
    from hnf_cli.io.outputs import write_json_report
    from hnf_cli.methods import check_fit_k, check_length
    from hnf_cli.point_queries import OperatorOptions, check_options

    checkpoint, mesh = Path(checkpoint), Path(mesh)
    method_list = _names(methods, (*NORMAL_METHODS, *FRAMEWORK_METHODS))  # native: on request only
    has_curvature = curvature_methods.strip() if isinstance(curvature_methods, str) else len(curvature_methods)
    curv_list = _names(curvature_methods, MESH_CURVATURE_METHODS) if has_curvature else []
    for name, value in (("--sigma", sigma), ("--gad-sigma", gad_sigma), ("--h", h), ("--sfd-h", sfd_h),
                        ("--curvature-sigma", curvature_sigma), ("--curvature-h", curvature_h)):
        if value is not None:
            check_length(name, value, upper=max(SIGMA_GRID))  # whatever `sweep-sigma` may choose
    require_positive("--fscore-tau", fscore_tau)
    check_options(OperatorOptions(k=k, sampler=sampler, degree=degree, chunk=chunk, seed=seed))
    check_seed(seed)
    if mc_resolution < 8:
        raise HnfUsageError(f"--mc-resolution must be at least 8, got {mc_resolution}")
    if surface:
        check_memory(f"--mc-resolution {mc_resolution}", mc_resolution**3 * BYTES_PER_VOXEL,
                     "use a lower --mc-resolution (256 is the default) or --no-surface")
    if k is not None and ("polyfit" in method_list or "polyfit" in curv_list or "gad" in method_list):
        check_fit_k(k, 2 if "polyfit" in curv_list or degree == 2 else 1, option="--k")
    out = Path(output) if output is not None else Path(f"{checkpoint.stem}-eval.json")
    md_path = out.with_suffix(".md")
    started = time.perf_counter()
    n_tasks = len(method_list) + len(curv_list)
    work = add_work(*(operator_work(METHODS[m].base, eval_points, k=fit_samples(
                        "gad" if m == "gad" else "quadratic" if degree == 2 else "linear", sampler, k)[1],
                        samples=METHODS[m].samples) for m in method_list),
                    *(operator_work(m, eval_points, k=fit_samples("quadratic", sampler, k)[1], curvature=True)
                      for m in curv_list),
                    {"forward": mc_resolution**3 if surface else 0})
    ckpt, truth, torch_device = prepare_mesh_job(checkpoint, mesh, (out, md_path), force, device, eval_points,
                                                 seed, reporter, True, compile_field, work, source=source)
    lengths = {"polyfit_sigma": sigma, "gad_sigma": gad_sigma, "fd_h": h, "sfd_h": sfd_h,
               "curvature_sigma": curvature_sigma, "curvature_h": curvature_h}
    settings = MethodSettings.on_field(ckpt.field, lengths, k=k, sampler=sampler, degree=degree, seed=seed,
                                       chunk=chunk)
    with reporter.bar("evaluate", n_tasks * len(truth.points)) as update:
        done = {"base": 0, "task": None}

        def progress(task: str, n: int) -> None:
            if task != done["task"]:
                if done["task"] is not None:
                    done["base"] += len(truth.points)
                done["task"] = task
            update(done["base"] + n)

        rows = evaluate_methods(ckpt.field, truth, method_list, settings, curv_list, progress=progress)
    report = {"checkpoint": str(checkpoint), "checkpoint_sha256": ckpt.sha256, "mesh": str(mesh),
              "eval_points": len(truth.points), "frame": "normalised (sigma, h, curvature)",
              "settings": settings_dict(settings), "rows": rows}
    if surface:
        from hnf_cli.evaluation.ground_truth import load_mesh_arrays
        from hnf_cli.evaluation.surface import surface_metrics

        vertices, faces = load_mesh_arrays(mesh)
        ref = (vertices - np.asarray(ckpt.center)) * ckpt.scale
        with reporter.status("marching cubes, Chamfer and F-score"):
            report["surface"] = surface_metrics(ckpt.field, ref, faces, resolution=mc_resolution, tau=fscore_tau,
                                                seed=seed, device=torch_device)
    report["compile"] = compile_report(ckpt.field)
    report["seconds"] = time.perf_counter() - started
    markdown = markdown_table(rows, title=f"{checkpoint.name} vs {mesh.name} ({len(truth.points)} points)")
    if surface:
        sm = report["surface"]
        markdown += (f"\nSurface (marching cubes {sm['resolution']}^3): Chamfer {sm['chamfer']:.3e}, "
                     f"F-score@{sm['tau']} {sm['fscore']:.4f} (normalised frame)\n")
    write_json_report(out, report, force=force)
    with atomic_output(md_path, force=force) as tmp:
        tmp.write_text(markdown)
    return EvaluationReport(json_path=out, markdown_path=md_path, rows=rows, surface=report.get("surface"),
                            eval_points=len(truth.points), report=report)


@dataclass
class SweepReport:
    """What :func:`sweep_sigma` found and wrote."""

    json_path: Path
    plot_path: Path
    parameter: str
    """``"sigma"`` or ``"h"``."""
    criterion: str
    """``"ang_deg"`` (normals) or ``"rre_mean"`` (curvature)."""
    best: float
    best_score: float
    result: Any
    """The :class:`~hnf_cli.evaluation.sweep.SweepResult` (every value tried and its score)."""
    report: dict[str, Any]
    """The JSON report (also written to ``json_path``)."""


def sweep_sigma(checkpoint: str | Path, mesh: str | Path | None = None, *, target: str = "normals",
                method: str = "polyfit", k: int | None = None, sampler: str | None = None, degree: int = 1,
                fine: int = 20,
                eval_points: int = 8192, output: Path | None = None, chunk: int | None = None, seed: int = 0,
                device: str = "cpu", compile_field: bool | None = None, force: bool = False,
                reporter: Reporter = SILENT, source: Any = None, reference: str | None = None) -> SweepReport:
    """Telescopic search of an operator's sigma (or FD's h) against ``mesh``'s ground truth, beside
    the ground-truth-free criterion of ``--sigma auto`` (:mod:`hnf_cli.operators.bandwidth`) for the
    sigma operators; without ``mesh`` the criterion alone (its choice is then ``best``).

    Writes the curve(s) as JSON to ``output`` (default CKPT-sweep-TARGET-METHOD.json) and a PNG
    plot beside it.
    """
    from hnf_cli.evaluation.evaluate import MethodSettings, evaluate_curvature, evaluate_normals, settings_dict
    from hnf_cli.evaluation.sweep import H_GRID, SIGMA_GRID, plot_sweep, telescopic_search
    from hnf_cli.io.atomic import atomic_output
    from hnf_cli.io.outputs import write_json_report
    from hnf_cli.methods import SWEPT_NORMAL_METHODS, check_fit_k
    from hnf_cli.point_queries import OperatorOptions, check_options

    checkpoint = Path(checkpoint)
    mesh = Path(mesh) if mesh is not None else None
    if target not in ("normals", "curvature"):
        raise HnfUsageError(f"unknown --target {target!r}; choose normals or curvature")
    allowed = SWEPT_NORMAL_METHODS if target == "normals" else MESH_CURVATURE_METHODS
    if method not in allowed:
        raise HnfUsageError(f"--method {method!r} cannot be swept for {target}; choose one of {', '.join(allowed)}")
    if mesh is None and METHODS[method].parameter != "sigma":
        raise HnfUsageError(f"sweep-sigma without --mesh plots the sigma criterion, which needs a sigma method "
                            f"(polyfit{', gad' if target == 'normals' else ''}); --method {method} needs --mesh")
    if fine < 0:
        raise HnfUsageError(f"--fine must be >= 0, got {fine}")
    check_options(OperatorOptions(k=k, sampler=sampler, degree=degree, chunk=chunk, seed=seed))
    check_seed(seed)
    if k is not None and method in ("polyfit", "gad"):
        check_fit_k(k, 2 if target == "curvature" or degree == 2 else 1, option="--k")
    out = Path(output) if output is not None else Path(f"{checkpoint.stem}-sweep-{target}-{method}.json")
    png = out.with_suffix(".png")
    if mesh is None:
        return _criterion_only(checkpoint, target, method, k, sampler, degree, seed, device, out, png, force,
                               reporter, source, reference)
    started = time.perf_counter()
    operator = "gad" if method == "gad" else ("quadratic" if target == "curvature" or degree == 2 else "linear")
    # the telescopic search evaluates about a dozen candidate lengths
    work = operator_work(METHODS[method].base, 12 * eval_points, k=fit_samples(operator, sampler, k)[1],
                         samples=METHODS[method].samples, curvature=target == "curvature")
    ckpt, truth, _ = prepare_mesh_job(checkpoint, mesh, (out, png), force, device, eval_points, seed, reporter,
                                      False, compile_field, work, source=source)
    settings = MethodSettings(k=k, sampler=sampler, degree=degree, seed=seed, chunk=chunk)
    criterion = "ang_deg" if target == "normals" else "rre_mean"
    evaluate_one = evaluate_normals if target == "normals" else evaluate_curvature
    parameter = METHODS[method].parameter
    rows = []

    def objective(value: float) -> float:
        row = evaluate_one(ckpt.field, truth, method, value, settings)
        rows.append(row)
        return row[criterion]

    grid = SIGMA_GRID if parameter == "sigma" else H_GRID
    with reporter.bar(f"sweep {parameter}", len(grid) + fine) as update:
        result = telescopic_search(objective, grid, fine=fine, progress=lambda done, total: update(done))
    report = {"checkpoint": str(checkpoint), "checkpoint_sha256": ckpt.sha256, "mesh": str(mesh),
              "target": target, "method": method, "parameter": parameter, "criterion": criterion,
              "best": result.best, "best_score": result.best_score, "bracket": result.bracket,
              "coarse_grid": list(grid), "curve": [{"value": v, "score": sc} for v, sc in result.curve],
              "rows": rows, "eval_points": len(truth.points), "settings": settings_dict(settings),
              "compile": compile_report(ckpt.field), "seconds": time.perf_counter() - started}
    choice = None
    if parameter == "sigma":
        choice = _criterion(ckpt, target, method, k, sampler, degree, seed, device, reporter, reference)
        report["sigma_criterion"] = choice.report()
    write_json_report(out, report, force=force)
    with atomic_output(png, force=force) as tmp:
        plot_sweep(result, str(tmp), xlabel=f"{parameter} (normalised frame)",
                   ylabel="mean angle error (deg)" if target == "normals" else "mean RRE",
                   title=f"{checkpoint.stem}: {method} {target}", criterion=choice)
    return SweepReport(json_path=out, plot_path=png, parameter=parameter, criterion=criterion, best=result.best,
                       best_score=result.best_score, result=result, report=report)



def _criterion(ckpt: Any, target: str, method: str, k: int, sampler: str, degree: int, seed: int, device: str,
               reporter: Reporter, reference: str | None = None) -> Any:
    """The ``--sigma auto`` criterion's curve and choice on a loaded checkpoint (cached); against
    ``reference`` where one is given."""
    from hnf_cli.jobs.common import choose_sigma
    from hnf_cli.point_queries import OperatorOptions

    opts = OperatorOptions(method=method, k=k, sampler=sampler, degree=degree, seed=seed, sigma_mode="auto",
                           reference=reference)
    choice = choose_sigma(ckpt, opts, target, reporter, device)[1]
    if choice is None:
        raise HnfError(f"--reference {reference}: no reference to choose sigma against (the training mesh the "
                       "checkpoint records is missing or has changed)")
    return choice


def _criterion_only(checkpoint: Path, target: str, method: str, k: int, sampler: str, degree: int, seed: int,
                    device: str, out: Path, png: Path, force: bool, reporter: Reporter,
                    source: Any = None, reference: str | None = None) -> SweepReport:
    """sweep-sigma without a mesh: the criterion against sigma, its choice, JSON + PNG."""
    from hnf_cli.evaluation.sweep import plot_sweep
    from hnf_cli.interop.sources import load_source
    from hnf_cli.io.atomic import atomic_output, check_output_path
    from hnf_cli.io.outputs import write_json_report
    from hnf_cli.jobs.common import resolve_device

    for path in (out, png):
        check_output_path(path, force)
    started = time.perf_counter()
    torch_device = resolve_device(device)
    ckpt = load_source(checkpoint, torch_device, options=source)
    choice = _criterion(ckpt, target, method, k, sampler, degree, seed, torch_device, reporter, reference)
    score = min((c for c in choice.criterion if np.isfinite(c)), default=float("nan"))
    report = {"checkpoint": str(checkpoint), "checkpoint_sha256": ckpt.sha256, "mesh": None, "target": target,
              "method": method, "parameter": "sigma", "criterion": "sigma_criterion", "best": choice.sigma,
              "best_score": score, "sigma_criterion": choice.report(), "settings": {
                  # the criterion's samples: the given ones, else its own (the paper's)
                  "k": PAPER_SAMPLES[1] if k is None else k,
                  "sampler": PAPER_SAMPLES[0] if sampler is None else sampler,
                  "degree": degree, "seed": seed}, "seconds": time.perf_counter() - started}
    write_json_report(out, report, force=force)
    with atomic_output(png, force=force) as tmp:
        plot_sweep(None, str(tmp), xlabel="sigma (normalised frame)", ylabel="", criterion=choice,
                   title=f"{checkpoint.stem}: {method} {target} (no ground truth)")
    return SweepReport(json_path=out, plot_path=png, parameter="sigma", criterion="sigma_criterion",
                       best=choice.sigma, best_score=score, result=None, report=report)
