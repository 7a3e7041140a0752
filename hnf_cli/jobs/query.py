"""The ``hnf normals`` and ``hnf curvature`` jobs: an operator at query points of a checkpoint's
field, written as a points file with a JSON report beside it."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfUsageError
from hnf_cli.jobs.common import (
    BYTES_PER_CURVATURE_POINT,
    BYTES_PER_NORMALS_POINT,
    SILENT,
    Reporter,
    check_memory,
    check_non_finite,
    check_reference_mesh,
    check_seed,
    choose_sigma,
    compile_report,
    is_compiled,
    maybe_compiled,
    non_finite_rows,
    operator_work,
    resolve_device,
    source_frame,
    warn_if_other_mesh,
)


@dataclass
class QueryReport:
    """What :func:`query_normals` / :func:`query_curvature` computed and wrote."""

    output: str
    """The points file written (``"-"``: standard output)."""
    report_path: Path | None
    """The JSON report written beside it (None with ``"-"``)."""
    points: np.ndarray
    """Query points ``(N, m)`` in the source (mesh) frame (``(0, m)`` for a run block by block:
    the output file holds them)."""
    values: dict[str, np.ndarray]
    """Per-point datasets in the source frame (``normals``, ``sdf``, the curvature quantity);
    empty for a run block by block."""
    report: dict[str, Any]
    """The report: settings, timings, |grad| statistics, accuracy when a reference is known."""


def query_normals(checkpoint: str | Path, output: str | None = None, *, options: Any = None,
                  points: str | None = None, n: int = 4096, mesh: Path | None = None, device: str = "cpu",
                  compile_field: bool | None = None, force: bool = False, reporter: Reporter = SILENT,
                  source: Any = None, shard: str | None = None, workers: int | None = None,
                  scheduler: str | None = None) -> QueryReport:
    """Normals of a checkpoint's field at ``points`` (a file, mesh frame) or ``n`` points on its zero
    level set, by ``options`` (:class:`~hnf_cli.point_queries.OperatorOptions`; lengths in the normalised frame).

    ``shard`` (``"I/N"``), ``workers`` (a local Dask cluster) or ``scheduler`` (a Dask address),
    or an HDF5 / Zarr / ``.npy`` points file into such an output, run block by block
    (:mod:`hnf_cli.jobs.stream`)."""
    return _query("normals", Path(checkpoint), output, points, n, options, None, device, force, reporter,
                  mesh=mesh, compile_field=compile_field, source=source, scale_out=(shard, workers, scheduler))


def query_curvature(checkpoint: str | Path, output: str | None = None, *, quantity: str = "mean",
                    options: Any = None, points: str | None = None, n: int = 4096, mesh: Path | None = None,
                    device: str = "cpu", compile_field: bool | None = None, force: bool = False,
                    colormap: bool = True, reporter: Reporter = SILENT, source: Any = None, shard: str | None = None,
                    workers: int | None = None, scheduler: str | None = None) -> QueryReport:
    """Curvature ``quantity`` (mean, gaussian, laplacian, principal, hessian) of a checkpoint's field,
    in the source frame's units, at the points :func:`query_normals` would use (``shard``,
    ``workers``, ``scheduler`` as there)."""
    return _query("curvature", Path(checkpoint), output, points, n, options, quantity, device, force, reporter,
                  colormap=colormap, mesh=mesh, compile_field=compile_field, source=source,
                  scale_out=(shard, workers, scheduler))


def _query(kind: str, checkpoint: Path, output: str | None, points: str | None, n: int, opts: Any,
           quantity: str | None, device: str, force: bool, reporter: Reporter, colormap: bool = True,
           mesh: Path | None = None, compile_field: bool | None = None, source: Any = None,
           scale_out: tuple[str | None, int | None, str | None] = (None, None, None)) -> QueryReport:
    """Shared body of `normals` and `curvature`: points, operator, frames, files, report."""
    from hnf_cli.interop.sources import load_source
    from hnf_cli.io.atomic import check_output_path
    from hnf_cli.io.outputs import write_json_report, write_output
    from hnf_cli.point_queries import (
        OperatorOptions,
        analytic_accuracy,
        check_options,
        compute_curvature,
        compute_normals,
        gradient_norm_stats,
        query_points,
        resolved_options,
        to_source_frame,
    )

    opts = opts if opts is not None else OperatorOptions()
    check_options(opts, quantity=quantity)
    check_seed(opts.seed)
    if points is None:
        if n <= 0:
            raise HnfUsageError(f"--n must be a positive number of points, got {n}")
        check_memory(f"--n {n}", n * (BYTES_PER_CURVATURE_POINT if quantity else BYTES_PER_NORMALS_POINT),
                     "use fewer points, or run several jobs with different --seed")
    if mesh is not None:
        check_reference_mesh(mesh)
    out = output if output is not None else f"{checkpoint.stem}-{kind}.h5"
    if _streamed(out, points, mesh, scale_out, force, opts):  # block by block (issue 19)
        from hnf_cli.jobs.stream import parse_shard, stream_query

        shard, workers, scheduler = scale_out
        return stream_query(kind, checkpoint, out, points, n, opts, quantity, device, force, reporter, compile_field,
                            shard=parse_shard(shard), workers=workers, scheduler=scheduler, field_source=source)
    to_stdout = out == "-"
    report_path = None if to_stdout else Path(out).with_suffix(".report.json")
    if not to_stdout:
        check_output_path(out, force)
        check_output_path(report_path, force)
    torch_device = resolve_device(device)
    ckpt = load_source(checkpoint, torch_device, options=source, max_memory_mb=opts.max_memory_mb)
    started = time.perf_counter()
    if points is not None:  # read first: the number of points decides the automatic --compile
        pts, origin = query_points(ckpt, points_path=points, n=n, seed=opts.seed, device=torch_device)
    work = operator_work(opts.method, n if points is None else len(pts), k=resolved_options(opts, quantity).k,
                         samples=opts.samples, dim=ckpt.config.dim, curvature=quantity is not None)
    ckpt.field = maybe_compiled(ckpt.field, compile_field, work, torch_device)
    if points is None:
        pts, origin = query_points(ckpt, points_path=points, n=n, seed=opts.seed, device=torch_device)
    opts, choice = choose_sigma(ckpt, opts, "curvature" if quantity else "normals", reporter, torch_device)
    opts = resolved_options(opts, quantity)  # the sampler and k used, recorded in the report and the file
    point_sigma = None
    if choice is not None and opts.sigma_mode == "adaptive":
        from hnf_cli.operators.bandwidth import sigma_at

        point_sigma = sigma_at(choice, pts)
    with reporter.bar(kind, len(pts)) as update:
        if quantity is None:
            results = compute_normals(ckpt.field, pts, opts, progress=update, sigma=point_sigma)
        else:
            results = compute_curvature(ckpt.field, pts, quantity, opts, progress=update, sigma=point_sigma)
    seconds = time.perf_counter() - started
    source_points, datasets = to_source_frame(ckpt, pts, results, quantity)
    non_finite = check_non_finite(non_finite_rows(datasets, len(pts)), len(pts), f"hnf {kind}", reporter)
    if not str(out).lower().endswith((".h5", ".hdf5")):
        # the fit's uncertainty goes to HDF5 only: the columns of the text, PLY and NPY outputs
        # stay as they were (a per-point sigma, new with adaptive, goes everywhere)
        for name in ("normal_uncertainty_deg", "mean_curvature_uncertainty"):
            datasets.pop(name, None)
    report = {
        "command": kind, "checkpoint": str(checkpoint), "checkpoint_sha256": ckpt.sha256,
        "output": out, "points": int(len(pts)), "points_from": origin,
        **({"quantity": quantity} if quantity else {}), "settings": opts.to_attrs(),
        "device": str(torch_device), "compiled": is_compiled(ckpt.field), "compile": compile_report(ckpt.field),
        "seconds": seconds, "points_per_second": len(pts) / max(seconds, 1e-9),
        "gradient_norm": gradient_norm_stats(results["gradient"]), "non_finite_points": non_finite,
        **source_frame(ckpt),
    }
    if choice is not None:
        report["sigma_selection"] = choice.report()
    if opts.method == "native":  # which stencil and step the framework's own normals used
        from hnf_cli.length_scales import native_gradient

        report["native_gradient"] = native_gradient(ckpt.field).to_dict()
    accuracy = analytic_accuracy(ckpt, pts, results, quantity)
    if mesh is not None:
        accuracy = _mesh_accuracy(ckpt, mesh, source_points, datasets, quantity, reporter)
    if accuracy is not None:
        report["accuracy"] = accuracy
    if quantity is not None and results[quantity].ndim == 1:
        value = datasets[next(iter(datasets))]
        finite = value[np.isfinite(value)]
        report["value_stats"] = {"mean": float(finite.mean()) if len(finite) else float("nan"),
                                 "median": float(np.median(finite)) if len(finite) else float("nan"),
                                 "non_finite": int(len(value) - len(finite))}
    attrs = output_attrs(kind, opts, ckpt.sha256, origin, quantity, choice, source_frame(ckpt))
    write_output(out, points=source_points, values=datasets, attrs=attrs, force=force,
                 color_by="auto" if colormap else None)
    if report_path is not None:
        write_json_report(report_path, report, force=force)
        report["report"] = str(report_path)
    return QueryReport(output=out, report_path=report_path, points=source_points, values=datasets, report=report)


def output_attrs(kind: str, opts: Any, sha256: str, origin: str, quantity: str | None, choice: Any,
                 extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The attributes of a normals / curvature output file (in-memory and streamed runs alike);
    ``extra`` (a shard's rows) goes before the sigma choice."""
    import json

    from hnf_cli import __version__

    attrs = {"command": kind, **opts.to_attrs(), "checkpoint_sha256": sha256, "hnf_version": __version__,
             "frame": "source (mesh) frame; sigma and h in the normalised frame", "points_from": origin,
             **({"quantity": quantity} if quantity else {}), **(extra or {})}
    if choice is not None:
        # the file is a function of the inputs: no timing (that is in the report)
        attrs["sigma_selection"] = json.dumps({k: v for k, v in choice.report().items() if k != "seconds"})
    return attrs


def _streamed(out: str, points: str | None, mesh: Path | None, scale_out: tuple, force: bool, opts: Any) -> bool:
    """Whether the query runs block by block; checks its outputs first (see :mod:`hnf_cli.jobs.stream`)."""
    from hnf_cli.io.atomic import check_output_path
    from hnf_cli.jobs.stream import check_stream_request, parse_shard, wants_stream

    shard, workers, scheduler = scale_out
    parse_shard(shard)
    check_stream_request(out, mesh, shard, workers, scheduler)
    from hnf_cli.jobs.stream import STREAM_BLOCK

    chunk = getattr(opts, "chunk", None)
    if not wants_stream(points, out, mesh, shard, workers, scheduler, chunk or STREAM_BLOCK):
        return False
    if Path(out).suffix.lower() == ".zarr" and Path(out).is_dir():  # an existing Zarr store
        if not force:
            raise HnfUsageError(f"output {out} exists; pass --force to overwrite")
    else:
        check_output_path(out, force)
    check_output_path(Path(out).with_suffix(".report.json"), force)
    return True


def _mesh_accuracy(ckpt: Any, mesh: Path, source_points: np.ndarray, datasets: dict, quantity: str | None,
                   reporter: Reporter) -> dict:
    """Errors against the mesh's ground truth at each point's closest mesh point."""
    from hnf_cli.evaluation.ground_truth import ground_truth_at_points, load_mesh_arrays
    from hnf_cli.evaluation.metrics import curvature_metrics, normal_metrics

    warn_if_other_mesh(ckpt, mesh, reporter)
    vertices, faces = load_mesh_arrays(mesh)
    truth = ground_truth_at_points(vertices, faces, source_points)
    accuracy = {"reference": f"mesh {mesh} (closest point)", "normals": normal_metrics(datasets["normals"],
                                                                                       truth["normals"]),
                "distance_to_mesh_mean": float(truth["distance"].mean())}
    if "normal_uncertainty_deg" in datasets:
        from scipy.stats import spearmanr

        from hnf_cli.evaluation.metrics import angle_errors_deg

        errors = angle_errors_deg(datasets["normals"], truth["normals"])
        rho = spearmanr(datasets["normal_uncertainty_deg"], errors).statistic if len(errors) > 2 else float("nan")
        accuracy["normal_uncertainty_spearman"] = float(rho)
    if quantity == "mean":
        # RRE in the normalised frame, as in the paper and `hnf evaluate`
        accuracy["mean_curvature"] = curvature_metrics(datasets["mean_curvature"] / ckpt.scale,
                                                       truth["mean_curvature"] / ckpt.scale)
    return accuracy
