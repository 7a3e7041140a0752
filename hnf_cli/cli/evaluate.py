"""``hnf evaluate`` and ``hnf sweep-sigma``: operators against a mesh's ground truth (work:
:mod:`hnf_cli.jobs.evaluate`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from hnf_cli.cli.options import (
    GAD_SIGMA_HELP,
    ChunkOpt,
    CompileOpt,
    ConfigOpt,
    DeviceOpt,
    EvalPointsOpt,
    FieldArg,
    FieldOpt,
    ForceOpt,
    FrameMeshOpt,
    FrameOpt,
    JsonOpt,
    KOpt,
    QuietOpt,
    ReferenceOpt,
    SamplerOpt,
    SeedOpt,
    StepOpt,
    TrustCodeOpt,
    import_source,
)
from hnf_cli.cli.support import ConsoleReporter, emit_report, handle_errors
from hnf_cli.methods import MESH_CURVATURE_METHODS, METHODS, NORMAL_METHODS, SWEPT_NORMAL_METHODS, length_default_help

POLYFIT, GAD, FD, SFD = (METHODS[name] for name in ("polyfit", "gad", "fd", "sfd"))
SWEPT_HELP = (", ".join(f"{name} ({METHODS[name].parameter})" for name in SWEPT_NORMAL_METHODS)
              + "; curvature: " + " or ".join(MESH_CURVATURE_METHODS) + ".")
"""``sweep-sigma --method``: what can be swept, with its length parameter."""

SIGMA = POLYFIT.default


@handle_errors
def evaluate(
    mesh: Annotated[Path, typer.Option("--mesh", help="Reference mesh (ground-truth normals and curvature).")],
    checkpoint: FieldArg = None,
    methods: Annotated[str, typer.Option("--methods", help="Comma-separated normal operators: "
                                         + ", ".join(NORMAL_METHODS) + ".")] = ",".join(NORMAL_METHODS),
    curvature_methods: Annotated[str, typer.Option("--curvature-methods", help="Mean-curvature operators: "
                                                   + ", ".join(MESH_CURVATURE_METHODS) + " (empty for none).")]
    = ",".join(MESH_CURVATURE_METHODS),
    sigma: Annotated[Optional[float], typer.Option("--sigma", help="polyfit sigma for normals. "
                                                   + length_default_help("polyfit"), show_default=False)] = None,
    gad_sigma: Annotated[Optional[float], typer.Option("--gad-sigma", help=GAD_SIGMA_HELP + " "
                                                       + length_default_help("gad"), show_default=False)] = None,
    h: Annotated[Optional[float], typer.Option("--h", help="FD step for normals. " + length_default_help("fd"),
                                               show_default=False)] = None,
    sfd_h: Annotated[Optional[float], typer.Option("--sfd-h", help="SFD step. " + length_default_help("sfd"),
                                                   show_default=False)] = None,
    curvature_sigma: Annotated[Optional[float], typer.Option("--curvature-sigma", help="polyfit sigma for curvature. "
                                                             + length_default_help("polyfit", curvature=True),
                                                             show_default=False)] = None,
    curvature_h: Annotated[Optional[float], typer.Option("--curvature-h", help="FD step for curvature. "
                                                         + length_default_help("fd", curvature=True),
                                                         show_default=False)] = None,
    k: KOpt = None,
    sampler: SamplerOpt = None,
    degree: Annotated[int, typer.Option("--degree", help="polyfit degree for normals.")] = 1,
    eval_points: EvalPointsOpt = 2**18,
    surface: Annotated[bool, typer.Option("--surface/--no-surface", help="Chamfer distance and F-score of the "
                                          "marching-cubes surface.")] = True,
    mc_resolution: Annotated[int, typer.Option("--mc-resolution", help="Marching-cubes grid resolution.")] = 256,
    fscore_tau: Annotated[float, typer.Option("--fscore-tau", help="F-score distance threshold (normalised "
                                              "frame).")] = 0.005,
    output: Annotated[Optional[Path], typer.Option("--output", "-o", help="JSON report (default "
                                                   "CKPT-eval.json); a Markdown table is written beside it.")]
    = None,
    chunk: ChunkOpt = None,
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
) -> None:
    """Accuracy of each operator against a mesh's ground truth, with timings.

    Normals: L2, mean angle, AA@1, AA@2; mean curvature: RRE; the field's surface:
    Chamfer distance and F-score of its marching-cubes mesh.
    """
    from hnf_cli.jobs.evaluate import evaluate_checkpoint

    checkpoint, source = import_source(checkpoint, config, frame, frame_from_mesh, field, trust_file_code, step)
    result = evaluate_checkpoint(checkpoint, mesh, methods=methods, curvature_methods=curvature_methods, sigma=sigma,
                                 gad_sigma=gad_sigma, h=h, sfd_h=sfd_h, curvature_sigma=curvature_sigma,
                                 curvature_h=curvature_h, k=k, sampler=sampler, degree=degree,
                                 eval_points=eval_points, surface=surface, mc_resolution=mc_resolution,
                                 fscore_tau=fscore_tau, output=output, chunk=chunk, seed=seed, device=device,
                                 compile_field=compile_field, force=force, reporter=ConsoleReporter(quiet),
                                 source=source)
    if as_json:
        emit_report(result.report, as_json=True, title="")
        return
    _print_table(result, checkpoint, mesh)
    if result.surface is not None:
        sm = result.surface
        typer.echo(f"surface: Chamfer {sm['chamfer']:.3e}, F-score@{sm['tau']} {sm['fscore']:.4f} "
                   f"(marching cubes {sm['resolution']}^3, normalised frame)")
    typer.echo(f"report: {result.json_path} and {result.markdown_path}")


def _print_table(result, checkpoint: Path, mesh: Path) -> None:
    """The rows of an evaluation as a rich table on stdout."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"hnf evaluate: {checkpoint.name} vs {mesh.name} ({result.eval_points} points)")
    for col in ("target", "method", "parameter", "L2", "Ang", "AA@1", "AA@2", "RRE", "s"):
        table.add_column(col, justify="right" if col not in ("target", "method", "parameter") else "left")
    for r in result.rows:
        param = "-" if r["value"] is None else f"{r['parameter']}={r['value']:.4g}"
        if r["target"] == "normals":
            cells = [f"{r['l2']:.4f}", f"{r['ang_deg']:.3f}", f"{r['aa1']:.1f}", f"{r['aa2']:.1f}", "-"]
        else:
            cells = ["-", "-", "-", "-", f"{r['rre_mean']:.4f}"]
        table.add_row(r["target"], r["method"], param, *cells, f"{r['seconds']:.1f}")
    Console(width=max(Console().width, 110)).print(table)


@handle_errors
def sweep_sigma(
    checkpoint: FieldArg = None,
    mesh: Annotated[Optional[Path], typer.Option("--mesh", help="Reference mesh (ground truth). Without it: the "
                                                  "ground-truth-free criterion of --sigma auto against sigma.")]
    = None,
    target: Annotated[str, typer.Option("--target", help="normals (criterion: mean angle) or curvature "
                                        "(criterion: mean RRE).")] = "normals",
    method: Annotated[str, typer.Option("--method", "-m", help=SWEPT_HELP)] = "polyfit",
    k: KOpt = None,
    sampler: SamplerOpt = None,
    degree: Annotated[int, typer.Option("--degree", help="polyfit degree for normals.")] = 1,
    fine: Annotated[int, typer.Option("--fine", help="Values in the second, zoomed level (the paper: 20; 0 "
                                      "for the coarse level only).")] = 20,
    eval_points: EvalPointsOpt = 8192,
    output: Annotated[Optional[Path], typer.Option("--output", "-o", help="Curve as JSON (default "
                                                   "CKPT-sweep-TARGET-METHOD.json); a PNG plot beside it.")]
    = None,
    chunk: ChunkOpt = None,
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
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print only the best value (for shell capture); "
                                        "no progress bar.")] = False,
    reference: ReferenceOpt = None,
) -> None:
    """Telescopic search of sigma (or FD's h) against a mesh's ground truth, beside the criterion of
    --sigma auto; without --mesh the criterion alone.

    Example: `sigma=$(hnf sweep-sigma bunny.ckpt --mesh bunny.obj --quiet)`.
    """
    from hnf_cli.jobs.evaluate import sweep_sigma as run_sweep

    checkpoint, source = import_source(checkpoint, config, frame, frame_from_mesh, field, trust_file_code, step)
    result = run_sweep(checkpoint, mesh, target=target, method=method, k=k, sampler=sampler, degree=degree, fine=fine,
                       eval_points=eval_points, output=output, chunk=chunk, seed=seed, device=device,
                       compile_field=compile_field, force=force, reporter=ConsoleReporter(quiet), source=source,
                       reference=reference)
    if quiet:
        typer.echo(f"{result.best:.6g}")
    elif as_json:
        emit_report(result.report, as_json=True, title="")
    else:
        typer.echo(f"best {result.parameter} = {result.best:.6g} ({result.criterion} {result.best_score:.4g}); "
                   f"curve: {result.json_path}, plot: {result.plot_path}")
