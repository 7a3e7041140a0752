"""``hnf mesh``: a field's surface as a mesh with accurate per-vertex normals and curvature (work:
:func:`hnf_cli.jobs.mesh.mesh_checkpoint`)."""

from __future__ import annotations

from pathlib import Path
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
    QuietOpt,
    SamplerOpt,
    SchedulerOpt,
    SeedOpt,
    SigmaChoiceOpt,
    StepOpt,
    TrustCodeOpt,
    WorkersOpt,
    import_source,
    sigma_settings,
)
from hnf_cli.cli.support import ConsoleReporter, emit_report, handle_errors
from hnf_cli.errors import HnfUsageError


@handle_errors
def mesh(
    checkpoint: FieldArg = None,
    output: Annotated[Optional[Path], typer.Option("--output", "-o", help="Mesh file: .ply (binary; normals, "
                                                   "curvature as properties and as `quality`, colours), .obj "
                                                   "(vn), .off or .glb. Default CKPT-mesh.ply.")] = None,
    resolution: Annotated[int, typer.Option("--resolution", help="Marching-cubes samples per axis over the "
                                            "field's cube (at least 16).")] = 256,
    normals: Annotated[str, typer.Option("--normals", help="Per-vertex normals: polyfit, ad, fd, gad, sfd, or "
                                         "mesh (the mesh's own area-weighted normals).")] = "polyfit",
    curvature: Annotated[str, typer.Option("--curvature", help="Per-vertex curvature: none, mean, gaussian or "
                                           "principal (k1, k2).")] = "none",
    snap: Annotated[bool, typer.Option("--snap/--no-snap", help="Move the vertices onto the zero level set "
                                       "by Newton steps before computing normals.")] = True,
    color: Annotated[bool, typer.Option("--color/--no-color", help="Colour the vertices by curvature.")] = True,
    reference: Annotated[Optional[Path], typer.Option("--mesh", help="Reference mesh: Chamfer distance, F-score "
                                                      "and per-vertex normal errors in the report.")] = None,
    sigma: SigmaChoiceOpt = None,
    sigma_reference: Annotated[Optional[str], typer.Option("--reference", help="With --sigma auto: choose sigma "
                                                           "against the data the field was fitted to (a point cloud "
                                                           "or mesh, or `source`; see hnf normals --help).")] = None,
    h: HOpt = None,
    k: KOpt = None,
    sampler: SamplerOpt = None,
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
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
) -> None:
    """Extract the field's surface (block-wise marching cubes) with operator normals per vertex.

    Example: `hnf mesh bunny.ckpt -o bunny.ply --curvature mean` (open it in MeshLab).
    """
    from hnf_cli.jobs.mesh import MeshOptions, mesh_checkpoint
    from hnf_cli.methods import OperatorOptions

    chosen = sigma_settings(sigma)
    if chosen.get("sigma_mode") == "adaptive":
        raise HnfUsageError("hnf mesh takes --sigma as a number or auto; adaptive is for hnf normals and curvature")
    operator = OperatorOptions(method="polyfit", **chosen, h=h, k=k, sampler=sampler, seed=seed, chunk=chunk,
                               max_memory_mb=max_memory, reference=sigma_reference)
    options = MeshOptions(resolution=resolution, normals=normals, curvature=curvature, snap=snap, color=color,
                          operator=operator)
    checkpoint, source = import_source(checkpoint, config, frame, frame_from_mesh, field, trust_file_code, step)
    result = mesh_checkpoint(checkpoint, output, options=options, reference=reference, device=device,
                             compile_field=compile_field, force=force, reporter=ConsoleReporter(quiet), source=source,
                             workers=workers, scheduler=scheduler)
    emit_report(result.report, as_json=as_json, title="hnf mesh")
