"""``hnf normals`` and ``hnf curvature``: an operator at query points of a field (work:
:mod:`hnf_cli.jobs.query`)."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from hnf_cli.cli.options import (
    ChunkOpt,
    CompileOpt,
    ConfigOpt,
    DeviceOpt,
    FieldArg,
    FieldOpt,
    ForceOpt,
    FrameMeshOpt,
    FrameOpt,
    HOpt,
    JsonOpt,
    KOpt,
    MemOpt,
    MeshOpt,
    MethodOpt,
    NOpt,
    QueryPointsOpt,
    QuietOpt,
    ReferenceOpt,
    SamplerOpt,
    SchedulerOpt,
    SeedOpt,
    ShardOpt,
    SigmaChoiceOpt,
    StepOpt,
    TrustCodeOpt,
    WorkersOpt,
    import_source,
    sigma_settings,
)
from hnf_cli.cli.support import ConsoleReporter, emit_report, handle_errors, stderr
from hnf_cli.methods import length_default_help


@handle_errors
def normals(
    checkpoint: FieldArg = None,
    output: Annotated[Optional[str], typer.Option("--output", "-o", help="Output file: .h5 (points, normals, "
                                                  "sdf), .ply (nx ny nz), .npy, .csv/.xyz, or - for stdout. "
                                                  "Default CKPT-normals.h5.")] = None,
    method: MethodOpt = "polyfit",
    sigma: SigmaChoiceOpt = None,
    reference: ReferenceOpt = None,
    h: HOpt = None,
    k: KOpt = None,
    sampler: SamplerOpt = None,
    degree: Annotated[int, typer.Option("--degree", help="Polynomial degree of the fit (1 linear as in the "
                                        "paper, 2 quadratic).")] = 1,
    samples: Annotated[int, typer.Option("--samples", help="Random directions averaged by sfd (256 gives "
                                         "SFD_256).")] = 1,
    points: QueryPointsOpt = None,
    n: NOpt = 4096,
    mesh: MeshOpt = None,
    chunk: ChunkOpt = None,
    max_memory: MemOpt = None,
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    config: ConfigOpt = None,
    frame: FrameOpt = None,
    frame_from_mesh: FrameMeshOpt = None,
    field: FieldOpt = None,
    trust_file_code: TrustCodeOpt = False,
    step: StepOpt = None,
    compile_field: CompileOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
    shard: ShardOpt = None,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
) -> None:
    """Surface normals of a field by the polynomial fit or a baseline operator.

    Example: `hnf normals bunny.ckpt --sigma 1e-2 -o bunny-normals.ply`.
    """
    from hnf_cli.jobs.query import query_normals
    from hnf_cli.point_queries import OperatorOptions

    options = OperatorOptions(method=method, **sigma_settings(sigma), h=h, k=k, sampler=sampler, degree=degree,
                              samples=samples, seed=seed, chunk=chunk, max_memory_mb=max_memory, reference=reference)
    checkpoint, source = import_source(checkpoint, config, frame, frame_from_mesh, field, trust_file_code, step)
    result = query_normals(checkpoint, output, options=options, points=points, n=n, mesh=mesh, device=device,
                           compile_field=compile_field, force=force, reporter=ConsoleReporter(quiet), source=source,
                           shard=shard, workers=workers, scheduler=scheduler)
    _print_report(result, "normals", as_json)


@handle_errors
def curvature(
    checkpoint: FieldArg = None,
    output: Annotated[Optional[str], typer.Option("--output", "-o", help="Output file: .h5, .ply (value as a "
                                                  "vertex scalar and colour), .npy, .csv/.xyz, or -. Default "
                                                  "CKPT-curvature.h5.")] = None,
    quantity: Annotated[str, typer.Option("--quantity", help="mean, gaussian, laplacian, principal or "
                                          "hessian.")] = "mean",
    method: Annotated[str, typer.Option("--method", "-m", help="polyfit (quadratic fit) or fd (central-"
                                        "difference Hessian); ad is ~0 on ReLU hybrid fields.")] = "polyfit",
    sigma: Annotated[Optional[str], typer.Option("--sigma", help="Std of the Gaussian samples of the quadratic fit "
                                                 "(polyfit), normalised frame: a number, auto or adaptive. "
                                                 + length_default_help("polyfit", curvature=True),
                                                 show_default=False)] = None,
    reference: ReferenceOpt = None,
    h: Annotated[Optional[float], typer.Option("--h", help="Finite-difference step (fd), normalised frame. "
                                               + length_default_help("fd", curvature=True),
                                               show_default=False)] = None,
    k: KOpt = None,
    sampler: SamplerOpt = None,
    points: QueryPointsOpt = None,
    n: NOpt = 4096,
    mesh: MeshOpt = None,
    chunk: ChunkOpt = None,
    max_memory: MemOpt = None,
    no_color: Annotated[bool, typer.Option("--no-color", help="PLY: no colour map of the value.")] = False,
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    config: ConfigOpt = None,
    frame: FrameOpt = None,
    frame_from_mesh: FrameMeshOpt = None,
    field: FieldOpt = None,
    trust_file_code: TrustCodeOpt = False,
    step: StepOpt = None,
    compile_field: CompileOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
    shard: ShardOpt = None,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
) -> None:
    """Curvature (mean, Gaussian, principal), Laplacian or Hessian of a field.

    Sign convention: outward normal = +grad (SDF negative inside); a sphere of radius r
    has mean curvature +1/r. Values are in the mesh's units (1/length).
    """
    from hnf_cli.jobs.query import query_curvature
    from hnf_cli.point_queries import OperatorOptions

    options = OperatorOptions(method=method, **sigma_settings(sigma), h=h, k=k, sampler=sampler, seed=seed,
                              chunk=chunk, max_memory_mb=max_memory, reference=reference)
    checkpoint, source = import_source(checkpoint, config, frame, frame_from_mesh, field, trust_file_code, step)
    result = query_curvature(checkpoint, output, quantity=quantity, options=options, points=points, n=n, mesh=mesh,
                             device=device, compile_field=compile_field, force=force, colormap=not no_color,
                             reporter=ConsoleReporter(quiet), source=source, shard=shard, workers=workers,
                             scheduler=scheduler)
    _print_report(result, "curvature", as_json)


def _print_report(result, kind: str, as_json: bool) -> None:
    """The report on stdout, or on stderr when the points themselves went to stdout (``-o -``)."""
    if result.output == "-":
        import json

        stderr.print(json.dumps(result.report, default=str) if as_json else result.report, highlight=False)
    else:
        emit_report(result.report, as_json=as_json, title=f"hnf {kind}")
