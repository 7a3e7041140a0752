"""The ``hnf mesh`` job: a field's surface as a mesh file with accurate per-vertex normals and
curvature, and a JSON report beside it.

Steps: block-wise marching cubes of the zero level set
(:func:`hnf_cli.geometry.extraction.extract_surface`), Newton snapping of the vertices onto
the level set, per-vertex normals from an operator (polyfit by default; ``mesh`` keeps the
mesh's own area-weighted normals, what other exporters write), an optional curvature per
vertex (also written as ``quality``, the scalar MeshLab shows, plus a colour map) and, with a
reference mesh, Chamfer distance, F-score and per-vertex normal errors against it.

Frames: the work is done in the field's normalised frame; vertices, curvatures and distances
are written in the checkpoint's source (mesh) frame and units, like every hnf output. sigma
and h are normalised-frame lengths, as for ``hnf normals``.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfUsageError
from hnf_cli.jobs.common import (
    SILENT,
    Reporter,
    add_work,
    check_non_finite,
    check_reference_mesh,
    check_seed,
    compile_report,
    is_compiled,
    maybe_compiled,
    non_finite_rows,
    operator_work,
    resolve_device,
    source_frame,
)
from hnf_cli.methods import CURVATURE_METHODS, GRADIENT_METHODS, OperatorOptions, with_default_lengths

MESH_NORMALS: tuple[str, ...] = (*sorted(GRADIENT_METHODS), "mesh")
"""``--normals`` choices: an operator, or ``mesh`` for the mesh's own area-weighted normals."""
MESH_CURVATURES: tuple[str, ...] = ("none", "mean", "gaussian", "principal")


def expected_evaluations(options: MeshOptions) -> dict[str, int]:
    """Field evaluations a mesh job will make per compiled graph, roughly: marching cubes near
    the surface (about 15 % of the grid for a shape filling the cube) and the operators at
    about 3 R^2 vertices."""
    r, op = options.resolution, options.operator
    vertices = 3 * r**2
    works = [{"forward": int(0.15 * r**3)}]
    if options.normals != "mesh":
        normals = replace(op, method=options.normals).resolved()
        works.append(operator_work(options.normals, vertices, k=normals.k, samples=op.samples))
    if options.curvature != "none":
        works.append(operator_work(options.curvature_method, vertices, k=op.resolved("quadratic").k, curvature=True))
    return add_work(*works)


@dataclass(frozen=True)
class MeshOptions:
    """What :func:`mesh_checkpoint` extracts and computes (lengths in the normalised frame)."""

    resolution: int = 256
    """Grid samples per axis over the field's cube [-1, 1]^3."""
    normals: str = "polyfit"
    """Per-vertex normals: one of :data:`MESH_NORMALS`."""
    curvature: str = "none"
    """none | mean | gaussian | principal."""
    snap: bool = True
    """Move the vertices onto the zero level set (Newton steps) before computing normals."""
    snap_steps: int = 3
    color: bool = True
    """Colour the vertices by curvature (when one is computed)."""
    block: int = 8  # geometry.extraction.DEFAULT_BLOCK (not imported: this module stays torch-free)
    """Cells per marching-cubes block and axis: memory is about (block + 1)^3 values at a time."""
    curvature_sigma: float | None = None
    """The curvature's sigma where it differs from the normals' (``--sigma auto`` chooses each)."""
    operator: OperatorOptions = field(default_factory=OperatorOptions)
    """sigma, h, k, sampler, seed, chunk, max_memory_mb of the normals / curvature operator (k and
    sampler None: each fit's default, :data:`~hnf_cli.methods.FIT_SAMPLES`)."""

    @property
    def curvature_method(self) -> str:
        """The operator of the curvature: the normals' method where it has one, else polyfit."""
        return self.normals if self.normals in CURVATURE_METHODS else "polyfit"


@dataclass
class MeshReport:
    """What :func:`mesh_checkpoint` wrote: the mesh in the source frame and the report."""

    output: Path
    report_path: Path
    vertices: np.ndarray
    """(V, 3) float64, source frame."""
    faces: np.ndarray
    """(F, 3) int64, counter-clockwise seen from outside."""
    normals: np.ndarray
    """(V, 3) unit normals."""
    scalars: dict[str, np.ndarray]
    """Per-vertex values written as properties (curvatures, ``quality``), source-frame units."""
    report: dict[str, Any]


def check_mesh_options(options: MeshOptions, budget_bytes: int | None = None) -> MeshOptions:
    """Refuse bad values before any work (usage errors, exit 2)."""
    from hnf_cli.geometry.extraction import check_resolution
    from hnf_cli.point_queries import check_options

    check_resolution(options.resolution, budget_bytes)
    if options.normals not in MESH_NORMALS:
        raise HnfUsageError(f"unknown normals method {options.normals!r}; choose one of {', '.join(MESH_NORMALS)}")
    if options.curvature not in MESH_CURVATURES:
        raise HnfUsageError(f"unknown curvature {options.curvature!r}; choose one of {', '.join(MESH_CURVATURES)}")
    if not 0 <= options.snap_steps <= 20:
        raise HnfUsageError(f"--snap-steps must be in 0..20, got {options.snap_steps}")
    if options.block < 2:
        raise HnfUsageError(f"--block must be at least 2, got {options.block}")
    method = options.normals if options.normals != "mesh" else "polyfit"
    check_options(replace(options.operator, method=method))
    check_seed(options.operator.seed)
    return options


def mesh_checkpoint(checkpoint: str | Path, output: str | Path | None = None, *,
                    options: MeshOptions = MeshOptions(), reference: str | Path | None = None,
                    device: str = "cpu", compile_field: bool | None = None, force: bool = False,
                    reporter: Reporter = SILENT, source: Any = None, workers: int | None = None,
                    scheduler: str | None = None) -> MeshReport:
    """Extract a checkpoint's surface with per-vertex normals (and curvature) into a mesh file.

    ``workers`` (a local Dask cluster of that many processes) or ``scheduler`` (a Dask address)
    run the marching cubes' groups of blocks as Dask tasks (same mesh bit for bit); snapping
    and the vertex operators stay on this process.

    ``output`` ends in .ply, .obj, .off or .glb (default ``CKPT-mesh.ply``); the report goes
    to ``OUTPUT.report.json``. Nothing is written when anything fails. ``compile_field``
    None (the default) compiles each graph whose share of :func:`expected_evaluations` repays
    its compilation (:func:`~hnf_cli.fields.compile_policy.plan_graphs`).

    Examples
    --------
    >>> result = mesh_checkpoint("torus.ckpt", "torus.ply", options=MeshOptions(resolution=64))  # doctest: +SKIP
    >>> result.report["watertight"], result.report["euler_characteristic"]  # doctest: +SKIP
    (True, 0)
    """
    import trimesh

    from hnf_cli.evaluation.ground_truth import vertex_normals
    from hnf_cli.geometry.extraction import extract_surface, snap_to_surface
    from hnf_cli.interop.sources import load_source
    from hnf_cli.io.atomic import check_output_path
    from hnf_cli.io.limits import memory_budget_bytes
    from hnf_cli.io.mesh_files import check_mesh_output, write_mesh
    from hnf_cli.io.outputs import write_json_report

    checkpoint = Path(checkpoint)
    output = Path(output if output is not None else f"{checkpoint.stem}-mesh.ply")
    check_mesh_output(output)
    check_mesh_options(options, memory_budget_bytes(options.operator.max_memory_mb))
    if reference is not None:
        check_reference_mesh(Path(reference))
    report_path = output.with_suffix(".report.json")
    _check_dask_options(workers, scheduler)
    check_output_path(output, force)
    check_output_path(report_path, force)
    torch_device = resolve_device(device)
    ckpt = load_source(checkpoint, torch_device, options=source, max_memory_mb=options.operator.max_memory_mb)
    if ckpt.config.dim != 3:
        raise HnfUsageError(f"hnf mesh needs a 3D field; {checkpoint} is {ckpt.config.dim}D")
    # sigma / h not given: their defaults on this field (the curvature takes the normals' sigma)
    options = replace(options, operator=with_default_lengths(options.operator, ckpt.field, "normals"))
    plain_field = ckpt.field
    auto = compile_field is None
    ckpt.field = maybe_compiled(ckpt.field, compile_field, expected_evaluations(options), torch_device)
    compile_field = tuple(sorted(getattr(ckpt.field, "graphs", ())))  # what every Dask worker compiles too
    seconds: dict[str, float] = {}
    started = time.perf_counter()
    engine: dict[str, Any] = {"engine": "local"}
    run_groups = None
    if workers is not None or scheduler is not None:
        from hnf_cli.jobs.stream import BlockJob

        job = BlockJob(str(checkpoint), ckpt.sha256, None, options.operator, str(torch_device), compile_field,
                       source)
        run_groups = _dask_groups(job, options, workers, scheduler, engine)
    with reporter.bar("marching cubes (blocks near the surface)", 1) as update:
        vertices, faces, stats = extract_surface(ckpt.field, options.resolution, block=options.block,
                                                 device=torch_device,
                                                 progress=lambda done, total: update(done, total=total),
                                                 run_groups=run_groups)
    seconds["extract"] = time.perf_counter() - started
    snap: dict[str, Any] = {"enabled": options.snap and options.snap_steps > 0}
    if snap["enabled"]:
        t0 = time.perf_counter()
        with reporter.status("snapping the vertices onto the zero level set"):
            vertices, residuals = snap_to_surface(plain_field, vertices, steps=options.snap_steps,
                                                  max_step=2.0 / (options.resolution - 1), device=torch_device)
        snap.update(steps=options.snap_steps, **residuals)
        seconds["snap"] = time.perf_counter() - t0
    mesh_normals = vertex_normals(vertices, faces)
    normals, scalars = mesh_normals, {}
    options, choices = _auto_sigma(ckpt, options, torch_device, reporter)
    if options.normals != "mesh" or options.curvature != "none":
        normals, scalars, timing = _vertex_derivatives(ckpt, vertices, options, torch_device, reporter)
        normals = mesh_normals if options.normals == "mesh" else normals
        seconds.update(timing)
    non_finite = check_non_finite(non_finite_rows({"normals": normals, **scalars}, len(vertices)), len(vertices),
                                  "hnf mesh (vertex normals and values)", reporter)
    colors = None
    if "quality" in scalars and options.color:
        from hnf_cli.io.encode import colormap

        colors = colormap(scalars["quality"])
    source_vertices = vertices / ckpt.scale + np.asarray(ckpt.center)
    surface = trimesh.Trimesh(source_vertices, faces, process=False)
    report: dict[str, Any] = {
        "command": "mesh", "checkpoint": str(checkpoint), "checkpoint_sha256": ckpt.sha256, "output": str(output),
        "vertices": int(len(vertices)), "faces": int(len(faces)), "watertight": bool(surface.is_watertight),
        "euler_characteristic": int(surface.euler_number), "resolution": options.resolution,
        "extraction": {**asdict(stats), **engine}, "snap": snap, "normals": options.normals,
        "curvature": options.curvature,
        "settings": {**replace(options.operator, method=options.normals if options.normals != "mesh" else
                               "polyfit").resolved().to_attrs(), "method": options.normals,
                     **({"curvature_method": options.curvature_method,
                         "curvature_sampler": options.operator.resolved("quadratic").sampler,
                         "curvature_k": options.operator.resolved("quadratic").k}
                        if options.curvature != "none" else {})},
        "device": str(torch_device), "frame": "source (mesh) frame; sigma and h in the normalised frame",
        "compiled": is_compiled(ckpt.field), "compile": compile_report(ckpt.field),
        "compile_choice": "auto" if auto else "given", "non_finite_vertices": non_finite, **source_frame(ckpt),
    }
    if choices:
        report["sigma_selection"] = {target: choice.report() for target, choice in choices.items()}
    if reference is not None:
        t0 = time.perf_counter()
        with reporter.status("comparing with the reference mesh"):
            report["reference"] = compare_with_reference(ckpt, vertices, faces, normals, mesh_normals, reference)
        seconds["reference"] = time.perf_counter() - t0
    report["seconds"] = {**seconds, "total": time.perf_counter() - started}
    write_mesh(output, source_vertices, faces, normals=normals, scalars=scalars, colors=colors, force=force)
    write_json_report(report_path, report, force=force)
    report["report"] = str(report_path)
    return MeshReport(output, report_path, source_vertices, faces, normals, scalars, report)


def _auto_sigma(ckpt: Any, options: MeshOptions, device: Any, reporter: Reporter) -> tuple[MeshOptions, dict]:
    """``--sigma auto``: the normals' sigma (and, with a curvature, the curvature's, kept in
    :attr:`MeshOptions.curvature_sigma`) chosen as ``hnf normals`` / ``curvature`` choose them."""
    from hnf_cli.jobs.common import choose_sigma

    if options.operator.sigma_mode != "auto":
        return options, {}
    choices: dict[str, Any] = {}
    operator, curvature_sigma = options.operator, None
    if options.normals != "mesh":
        operator, choices["normals"] = choose_sigma(ckpt, replace(options.operator, method="polyfit"), "normals",
                                                    reporter, device)
    if options.curvature != "none":
        chosen, choices["curvature"] = choose_sigma(ckpt, replace(options.operator, method="polyfit"), "curvature",
                                                    reporter, device)
        curvature_sigma = chosen.sigma
    choices = {k: v for k, v in choices.items() if v is not None}
    return replace(options, operator=replace(operator, sigma_mode="fixed", reference=None),
                   curvature_sigma=curvature_sigma), choices


def _vertex_derivatives(ckpt: Any, vertices: np.ndarray, options: MeshOptions, device: Any,
                        reporter: Reporter) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, float]]:
    """Operator normals and the curvature at the vertices (normalised frame in, source units out)."""
    import torch

    from hnf_cli.point_queries import QUANTITY_DATASET, compute_curvature, compute_normals, to_source_frame

    points = torch.from_numpy(vertices).float().to(device)
    timing: dict[str, float] = {}
    normals = np.zeros_like(vertices)
    if options.normals != "mesh":
        t0 = time.perf_counter()
        with reporter.bar(f"{options.normals} normals", len(points)) as update:
            out = compute_normals(ckpt.field, points, replace(options.operator, method=options.normals),
                                  progress=update)
        normals = to_source_frame(ckpt, points, out)[1]["normals"]
        timing["normals"] = time.perf_counter() - t0
    scalars: dict[str, np.ndarray] = {}
    if options.curvature != "none":
        t0 = time.perf_counter()
        with reporter.bar(f"{options.curvature} curvature", len(points)) as update:
            sigma = options.curvature_sigma if options.curvature_sigma is not None else options.operator.sigma
            out = compute_curvature(ckpt.field, points, options.curvature,
                                    replace(options.operator, method=options.curvature_method, sigma=sigma),
                                    progress=update)
        value = to_source_frame(ckpt, points, out, options.curvature)[1][QUANTITY_DATASET[options.curvature]]
        if options.curvature == "principal":
            scalars["k1"], scalars["k2"] = value[:, 0], value[:, 1]
            scalars["quality"] = 0.5 * (value[:, 0] + value[:, 1])  # their mean: the mean curvature
        else:
            scalars[f"{options.curvature}_curvature"] = value
            scalars["quality"] = value
        timing["curvature"] = time.perf_counter() - t0
    return normals, scalars, timing


def compare_with_reference(ckpt: Any, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                           mesh_normals: np.ndarray, reference: str | Path) -> dict[str, Any]:
    """Chamfer distance and F-score (normalised frame, as ``hnf evaluate``) and per-vertex normal
    errors of ``normals`` and of the mesh's own ``mesh_normals`` against the reference's
    area-weighted normals interpolated at each vertex's closest point on it."""
    from hnf_cli.evaluation.ground_truth import ground_truth_at_points, load_mesh_arrays
    from hnf_cli.evaluation.metrics import normal_metrics
    from hnf_cli.evaluation.surface import chamfer_fscore

    ref_vertices, ref_faces = load_mesh_arrays(reference)
    ref_normalized = (ref_vertices - np.asarray(ckpt.center)) * ckpt.scale
    surface = chamfer_fscore(vertices, faces, ref_normalized, ref_faces)
    truth = ground_truth_at_points(ref_normalized, ref_faces, vertices)
    return {"mesh": str(reference), **surface, "normal_error": normal_metrics(normals, truth["normals"]),
            "mesh_normal_error": normal_metrics(mesh_normals, truth["normals"]),
            "distance_to_reference_mean": float(np.mean(truth["distance"]) / ckpt.scale)}


def _check_dask_options(workers: int | None, scheduler: str | None) -> None:
    if workers is not None and scheduler is not None:
        raise HnfUsageError("give either --workers or --scheduler, not both")
    if workers is not None and workers < 1:
        raise HnfUsageError(f"--workers must be a positive number of processes, got {workers}")
    if scheduler is not None:
        from hnf_cli.distributed.cluster import check_scheduler_address

        check_scheduler_address(scheduler)


@dataclass
class GroupResult:
    """One Dask task of ``hnf mesh``: :func:`~hnf_cli.geometry.extraction.mesh_group`'s blocks."""

    blocks: list
    seconds: float
    host: str = ""


def mesh_group_task(job: Any, index: int, payload: tuple[int, int, list[int]]) -> GroupResult:
    """A worker's share of the marching cubes: the group of blocks ``payload = (resolution, block,
    block indices)`` on the job's field (loaded once per worker)."""
    from hnf_cli.geometry.extraction import mesh_group
    from hnf_cli.jobs.stream import _checkpoint

    started = time.perf_counter()
    resolution, block, group = payload
    blocks = mesh_group(_checkpoint(job).field, resolution, block, group, job.device)
    return GroupResult(blocks, time.perf_counter() - started)


def _dask_groups(job: Any, options: MeshOptions, workers: int | None, scheduler: str | None,
                 engine: dict[str, Any]) -> Any:
    """A ``run_groups`` for :func:`extract_surface` that meshes the groups as Dask tasks."""
    from hnf_cli.distributed.cluster import connect
    from hnf_cli.distributed.tasks import map_blocks
    from hnf_cli.jobs.stream import _checkpoint

    def run(groups: list, consume: Any) -> None:
        with connect(workers=workers, scheduler=scheduler) as client:
            engine.update(map_blocks(client, mesh_group_task, job, [(i, i + 1) for i in range(len(groups))],
                                     lambda a, b: (options.resolution, options.block, groups[a]),
                                     lambda result: consume(result.blocks), prepare=_checkpoint))

    return run
