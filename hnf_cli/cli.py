"""The ``hnf`` command line: one thin function per subcommand (parse, progress, files).

The work itself lives in the library (fields, operators, training, evaluation, io).
"""

from __future__ import annotations

import sys
import time
from contextlib import nullcontext
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from hnf_cli import __version__
from hnf_cli.cli_options import (
    ChunkOpt,
    CompileOpt,
    DeviceOpt,
    ForceOpt,
    HOpt,
    JsonOpt,
    KOpt,
    MemOpt,
    MethodOpt,
    NOpt,
    PointsOpt,
    QuietOpt,
    ResumeOpt,
    SamplerOpt,
    SaveEveryOpt,
    SeedOpt,
    SigmaOpt,
)
from hnf_cli.cli_support import (
    check_memory,
    check_seed,
    emit_report,
    fail,
    handle_errors,
    maybe_compiled,
    progress_bar,
    require_positive,
    resolve_device,
    stderr,
)
from hnf_cli.errors import HnfError, HnfFileNotFoundError, HnfUsageError

app = typer.Typer(
    name="hnf",
    help="Accurate derivatives (normals, curvature) for hybrid neural fields.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


class Arch(str, Enum):
    ngp = "ngp"
    dense = "dense"
    triplane = "triplane"


class Shape(str, Enum):
    sphere = "sphere"
    torus = "torus"


def _version(value: bool) -> None:
    if value:
        typer.echo(f"hnf {__version__}")
        raise typer.Exit()


@app.callback()
def main_options(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """Accurate derivatives (normals, curvature) for hybrid neural fields."""



@app.command()
@handle_errors
def train(
    mesh: Annotated[Optional[Path], typer.Argument(help="Watertight triangle mesh (OBJ, PLY, STL, OFF).",
                                                   show_default=False)] = None,
    output: Annotated[Path, typer.Option("--output", "-o", help="Checkpoint file to write.")] = Path("field.ckpt"),
    shape: Annotated[Optional[Shape], typer.Option("--shape", help="Train on an exact analytic SDF instead "
                                                   "of a mesh.")] = None,
    arch: Annotated[Arch, typer.Option("--arch", help="Feature grid type.")] = Arch.ngp,
    dim: Annotated[int, typer.Option("--dim", help="Input dimension (2 only with --shape sphere).")] = 3,
    steps: Annotated[int, typer.Option("--steps", help="Optimisation steps.")] = 1000,
    batch: Annotated[int, typer.Option("--batch", help="Points per step.")] = 2**14,
    lr: Annotated[float, typer.Option("--lr", help="Initial Adam learning rate.")] = 1e-2,
    lr_final: Annotated[float, typer.Option("--lr-final", help="Learning rate at the last step "
                                            "(exponential decay).")] = 1e-3,
    pool_size: Annotated[int, typer.Option("--pool-size", help="Precomputed SDF samples to draw "
                                           "batches from.")] = 2**20,
    log2_table_size: Annotated[Optional[int], typer.Option("--log2-table-size",
                                                           help="Hash table size per level, log2 (ngp; "
                                                           "default 19).")] = None,
    eikonal: Annotated[float, typer.Option("--eikonal", help="Weight of the autodiff eikonal loss "
                                           "(baseline; the paper: 1e-3).")] = 0.0,
    fd_eikonal: Annotated[float, typer.Option("--fd-eikonal", help="Weight of the finite-difference eikonal "
                                              "loss (Neuralangelo's variant).")] = 0.0,
    fd_h: Annotated[float, typer.Option("--fd-h", help="Step of the FD eikonal loss (normalised frame).")]
    = 2 / 256,
    reg_from_step: Annotated[Optional[int], typer.Option("--reg-from-step", help="Warm-start regularised "
                                                         "training: MSE for this many steps, then the "
                                                         "polynomial-fit gradient-matching loss.")] = None,
    reg_lambda: Annotated[float, typer.Option("--reg-lambda", help="Weight of the gradient term after "
                                              "--reg-from-step.")] = 1.0,
    reg_sigma: Annotated[float, typer.Option("--reg-sigma", help="sigma of the polynomial-fit targets after "
                                             "--reg-from-step.")] = 1e-2,
    resume: ResumeOpt = False,
    save_every: SaveEveryOpt = 200,
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    compile_steps: Annotated[bool, typer.Option("--compile", help="Run the SDF (and FD-eikonal) forward and "
                                                "backward passes through torch.compile: measured 2.7x faster "
                                                "steps on a CPU after a one-off ~20 s compilation. Double-"
                                                "backward terms (--eikonal, --reg-from-step) stay eager.")] = False,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Fit a hybrid neural SDF to a mesh or an analytic shape and save a checkpoint.

    Examples: `hnf train --shape torus -o torus.ckpt`, `hnf train bunny.obj -o bunny.ckpt`.
    """
    import torch

    from hnf_cli.fields.checkpoint import Checkpoint, save_checkpoint
    from hnf_cli.fields.config import FieldConfig
    from hnf_cli.fields.field import HybridField
    from hnf_cli.io.outputs import check_output_path
    from hnf_cli.training.data import analytic_normal_error, prepare_source
    from hnf_cli.training.train import TrainConfig, train_sdf

    check_seed(seed)
    check_output_path(output, force)
    config = TrainConfig(steps=steps, batch=batch, lr=lr, lr_final=lr_final, pool_size=pool_size, seed=seed,
                         eikonal=eikonal, fd_eikonal=fd_eikonal, fd_h=fd_h, reg_from_step=reg_from_step,
                         reg_lambda=reg_lambda, reg_sigma=reg_sigma).validated()
    overrides = {} if log2_table_size is None else {"log2_table_size": log2_table_size}
    field_config = FieldConfig.preset(arch.value, dim=dim, **overrides)
    torch_device = resolve_device(device)
    state = _resume_state_path(output, resume, save_every, quiet)
    started = time.perf_counter()
    with stderr.status("computing the signed-distance training pool", spinner="dots") if not quiet \
            else nullcontext():
        source = prepare_source(mesh, shape.value if shape else None, pool_size=config.pool_size,
                                holdout=config.holdout, seed=seed, dim=dim)
    pool_seconds = time.perf_counter() - started
    torch.manual_seed(seed)
    field = HybridField(field_config).to(torch_device)
    settings = {"field": field_config.to_dict(), "source": repr(sorted(source.source.items())),
                "device": str(torch_device)}
    with progress_bar("training", config.steps, enabled=not quiet, extra="loss {task.fields[loss]:.3e}") as update:
        summary = train_sdf(field, source.pool, config,
                            progress=lambda step, loss: update(step, loss=loss) if step % 10 == 0
                            or step == config.steps else None,
                            state_path=state, save_every=save_every, settings=settings,
                            compile_steps=compile_steps)
    summary["pool_seconds"] = pool_seconds
    summary["sdf_mae_holdout_source_units"] = summary["sdf_mae_holdout"] / source.scale
    summary["device"] = str(torch_device)
    if source.shape is not None:
        summary.update(analytic_normal_error(field, source.shape, dim=dim))
    checkpoint = Checkpoint(field=field, center=source.center, scale=source.scale,
                            source=source.source, training=summary)
    sha = save_checkpoint(checkpoint, output, force=force)
    _finish_resume_state(state)
    report = {"output": str(output), "sha256": sha, "arch": arch.value, "source": source.source.get("path")
              or source.source.get("shape"), **{k: v for k, v in summary.items() if k != "config"},
              "total_seconds": time.perf_counter() - started}
    emit_report(report, as_json=as_json, title="hnf train")


def _resume_state_path(output: Path, resume: bool, save_every: int, quiet: bool) -> Optional[Path]:
    """OUTPUT.resume when the job saves or resumes states, else None."""
    from hnf_cli.training.resume import resume_path

    if save_every < 0:
        raise HnfUsageError(f"--save-every must be >= 0, got {save_every}")
    path = resume_path(output)
    if resume and not path.exists():
        raise HnfError(f"--resume: no resume state {path} (the run finished, or never saved one); "
                       "run without --resume")
    if not resume and path.exists():
        path.unlink()  # a stale state of an earlier run must not be resumed by accident later
    if resume and not quiet:
        stderr.print(f"[dim]resuming from {path}[/]", highlight=False)
    return path if (resume or save_every > 0) else None


def _finish_resume_state(path: Optional[Path]) -> None:
    from hnf_cli.training.resume import remove_resume_state

    if path is not None:
        remove_resume_state(path)


def _maybe_compiled(ckpt, compile_field: bool):
    """``ckpt`` with its field wrapped for ``--compile`` when asked."""
    ckpt.field = maybe_compiled(ckpt.field, compile_field)
    return ckpt


def _run_query(kind: str, checkpoint: Path, output: Optional[str], points: Optional[str], n: int,
               opts_kwargs: dict, quantity: Optional[str], device: str, force: bool, as_json: bool,
               quiet: bool, colormap: bool = True, mesh: Optional[Path] = None, compile_field: bool = False
               ) -> None:
    """Shared body of `normals` and `curvature`: points, operator, frames, files, report."""
    from hnf_cli.fields.checkpoint import load_checkpoint
    from hnf_cli.io.outputs import check_output_path, write_json_report, write_output
    from hnf_cli.query import (
        OperatorOptions,
        check_options,
        compute_curvature,
        compute_normals,
        gradient_norm_stats,
        query_points,
        to_source_frame,
    )

    opts = OperatorOptions(**opts_kwargs)
    check_options(opts, quantity=quantity)
    check_seed(opts.seed)
    if points is None:
        if n <= 0:
            raise HnfUsageError(f"--n must be a positive number of points, got {n}")
        check_memory(f"--n {n}", n * (_BYTES_PER_CURVATURE_POINT if quantity else _BYTES_PER_NORMALS_POINT),
                     "use fewer points, or run several jobs with different --seed")
    if mesh is not None:
        _check_reference_mesh(mesh)
    out = output if output is not None else f"{checkpoint.stem}-{kind}.h5"
    to_stdout = out == "-"
    report_path = None if to_stdout else Path(out).with_suffix(".report.json")
    if not to_stdout:
        check_output_path(out, force)
        check_output_path(report_path, force)
    torch_device = resolve_device(device)
    ckpt = _maybe_compiled(load_checkpoint(checkpoint, torch_device), compile_field)
    started = time.perf_counter()
    pts, origin = query_points(ckpt, points_path=points, n=n, seed=opts.seed, device=torch_device)
    with progress_bar(kind, len(pts), enabled=not quiet) as update:
        if quantity is None:
            results = compute_normals(ckpt.field, pts, opts, progress=update)
        else:
            results = compute_curvature(ckpt.field, pts, quantity, opts, progress=update)
    seconds = time.perf_counter() - started
    source_points, datasets = to_source_frame(ckpt, pts, results, quantity)
    report = {
        "command": kind, "checkpoint": str(checkpoint), "checkpoint_sha256": ckpt.sha256,
        "output": out, "points": int(len(pts)), "points_from": origin,
        **({"quantity": quantity} if quantity else {}), "settings": opts.to_attrs(),
        "device": str(torch_device), "seconds": seconds, "points_per_second": len(pts) / max(seconds, 1e-9),
        "gradient_norm": gradient_norm_stats(results["gradient"]),
    }
    from hnf_cli.query import analytic_accuracy

    accuracy = analytic_accuracy(ckpt, pts, results, quantity)
    if mesh is not None:
        accuracy = _mesh_accuracy(ckpt, mesh, source_points, datasets, quantity)
    if accuracy is not None:
        report["accuracy"] = accuracy
    if quantity is not None and results[quantity].ndim == 1:
        value = datasets[next(iter(datasets))]
        finite = value[np.isfinite(value)]
        report["value_stats"] = {"mean": float(finite.mean()) if len(finite) else float("nan"),
                                 "median": float(np.median(finite)) if len(finite) else float("nan"),
                                 "non_finite": int(len(value) - len(finite))}
    attrs = {"command": kind, **opts.to_attrs(), "checkpoint_sha256": ckpt.sha256, "hnf_version": __version__,
             "frame": "source (mesh) frame; sigma and h in the normalised frame", "points_from": origin,
             **({"quantity": quantity} if quantity else {})}
    write_output(out, points=source_points, values=datasets, attrs=attrs, force=force,
                 color_by="auto" if colormap else None)
    if report_path is not None:
        write_json_report(report_path, report, force=force)
        report["report"] = str(report_path)
    if to_stdout:
        import json as _json

        stderr.print(_json.dumps(report, default=str) if as_json else report, highlight=False)
    else:
        emit_report(report, as_json=as_json, title=f"hnf {kind}")


_BYTES_PER_NORMALS_POINT = 256
"""Rough memory of one query point in `normals` (float32 work arrays, float64 outputs, a copy to write)."""
_BYTES_PER_CURVATURE_POINT = 512
_BYTES_PER_TRUTH_POINT = 512
"""Rough memory of one ground-truth point (surface sample, normals, curvature, each operator's output)."""
_BYTES_PER_VOXEL = 40
"""Marching cubes: grid coordinates (float32 x 3, built by meshgrid and stack) and the values."""


def _check_reference_mesh(mesh: Path) -> None:
    """Refuse a reference mesh that cannot give ground truth: missing, empty, unreadable, not a
    closed (watertight) triangle mesh, or degenerate: the same checks as `hnf train`."""
    from hnf_cli.geometry.mesh import load_mesh

    load_mesh(mesh)


def _mesh_accuracy(ckpt, mesh: Path, source_points, datasets: dict, quantity: Optional[str]) -> dict:
    """Errors against the mesh's ground truth at each point's closest mesh point."""
    from hnf_cli.evaluation.ground_truth import ground_truth_at_points, load_mesh_arrays
    from hnf_cli.evaluation.metrics import curvature_metrics, normal_metrics

    _warn_if_other_mesh(ckpt, mesh)
    vertices, faces = load_mesh_arrays(mesh)
    truth = ground_truth_at_points(vertices, faces, source_points)
    accuracy = {"reference": f"mesh {mesh} (closest point)", "normals": normal_metrics(datasets["normals"],
                                                                                       truth["normals"]),
                "distance_to_mesh_mean": float(truth["distance"].mean())}
    if quantity == "mean":
        # RRE in the normalised frame, as in the paper and `hnf evaluate`
        accuracy["mean_curvature"] = curvature_metrics(datasets["mean_curvature"] / ckpt.scale,
                                                       truth["mean_curvature"] / ckpt.scale)
    return accuracy


def _warn_if_other_mesh(ckpt, mesh: Path) -> None:
    from hnf_cli.fields.checkpoint import file_sha256

    recorded = ckpt.source.get("sha256") if ckpt.source.get("kind") == "mesh" else None
    if recorded is not None and recorded != file_sha256(mesh):
        stderr.print(f"[yellow]warning:[/] {mesh} is not the mesh this field was trained on "
                     f"({ckpt.source.get('path')}); metrics compare different shapes",
                     highlight=False, soft_wrap=True)
    elif ckpt.source.get("kind") == "analytic":
        stderr.print(f"[yellow]warning:[/] this field was trained on an analytic {ckpt.source.get('shape')}, "
                     f"not on {mesh}", highlight=False, soft_wrap=True)


MeshOpt = Annotated[Optional[Path], typer.Option("--mesh", help="Reference mesh: add accuracy metrics against "
                                                 "its ground truth (closest mesh point) to the report.")]


@app.command()
@handle_errors
def normals(
    checkpoint: Annotated[Path, typer.Argument(help="Field checkpoint written by `hnf train`.")],
    output: Annotated[Optional[str], typer.Option("--output", "-o", help="Output file: .h5 (points, normals, "
                                                  "sdf), .ply (nx ny nz), .npy, .csv/.xyz, or - for stdout. "
                                                  "Default CKPT-normals.h5.")] = None,
    method: MethodOpt = "polyfit",
    sigma: SigmaOpt = 1e-2,
    h: HOpt = 2 / 128,
    k: KOpt = 256,
    sampler: SamplerOpt = "iid",
    degree: Annotated[int, typer.Option("--degree", help="Polynomial degree of the fit (1 linear as in the "
                                        "paper, 2 quadratic).")] = 1,
    samples: Annotated[int, typer.Option("--samples", help="Random directions averaged by sfd (256 gives "
                                         "SFD_256).")] = 1,
    points: PointsOpt = None,
    n: NOpt = 4096,
    mesh: MeshOpt = None,
    chunk: ChunkOpt = None,
    max_memory: MemOpt = None,
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    compile_field: CompileOpt = False,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Surface normals of a field by the polynomial fit or a baseline operator.

    Example: `hnf normals bunny.ckpt --sigma 1e-2 -o bunny-normals.ply`.
    """
    _run_query("normals", checkpoint, output, points, n,
               dict(method=method, sigma=sigma, h=h, k=k, sampler=sampler, degree=degree, samples=samples,
                    seed=seed, chunk=chunk, max_memory_mb=max_memory), None, device, force, as_json, quiet,
               mesh=mesh, compile_field=compile_field)


@app.command("curvature")
@handle_errors
def curvature_command(
    checkpoint: Annotated[Path, typer.Argument(help="Field checkpoint written by `hnf train`.")],
    output: Annotated[Optional[str], typer.Option("--output", "-o", help="Output file: .h5, .ply (value as a "
                                                  "vertex scalar and colour), .npy, .csv/.xyz, or -. Default "
                                                  "CKPT-curvature.h5.")] = None,
    quantity: Annotated[str, typer.Option("--quantity", help="mean, gaussian, laplacian, principal or "
                                          "hessian.")] = "mean",
    method: Annotated[str, typer.Option("--method", "-m", help="polyfit (quadratic fit) or fd (central-"
                                        "difference Hessian); ad is ~0 on ReLU hybrid fields.")] = "polyfit",
    sigma: SigmaOpt = 1e-2,
    h: Annotated[float, typer.Option("--h", help="Finite-difference step (fd), normalised frame.")] = 2 / 64,
    k: KOpt = 256,
    sampler: SamplerOpt = "iid",
    points: PointsOpt = None,
    n: NOpt = 4096,
    mesh: MeshOpt = None,
    chunk: ChunkOpt = None,
    max_memory: MemOpt = None,
    no_color: Annotated[bool, typer.Option("--no-color", help="PLY: no colour map of the value.")] = False,
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    compile_field: CompileOpt = False,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Curvature (mean, Gaussian, principal), Laplacian or Hessian of a field.

    Sign convention: outward normal = +grad (SDF negative inside); a sphere of radius r
    has mean curvature +1/r. Values are in the mesh's units (1/length).
    """
    _run_query("curvature", checkpoint, output, points, n,
               dict(method=method, sigma=sigma, h=h, k=k, sampler=sampler, seed=seed, chunk=chunk,
                    max_memory_mb=max_memory), quantity, device, force, as_json, quiet, colormap=not no_color,
               mesh=mesh, compile_field=compile_field)


@app.command()
@handle_errors
def finetune(
    checkpoint: Annotated[Path, typer.Argument(help="Pre-trained field checkpoint (M).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Fine-tuned checkpoint to write.")]
    = Path("tuned.ckpt"),
    sigma: Annotated[Optional[float], typer.Option("--sigma", help="sigma of the polynomial-fit targets "
                                                   "(normalised frame).")] = None,
    sigmas: Annotated[Optional[str], typer.Option("--sigmas", help="Ensemble: comma-separated sigmas (the "
                                                  "paper: 1e-3 to 1e-2); the best member is kept.")] = None,
    target: Annotated[str, typer.Option("--target", help="polyfit or fd targets.")] = "polyfit",
    hs: Annotated[Optional[str], typer.Option("--hs", help="FD target steps, comma-separated (the paper: "
                                              "2/2^i, 5 <= i <= 9).")] = None,
    steps: Annotated[int, typer.Option("--steps", help="Adam steps per member (the paper: 4000).")] = 400,
    lr: Annotated[float, typer.Option("--lr", help="Adam learning rate (the paper: 2e-3, constant).")] = 2e-3,
    lr_final: Annotated[Optional[float], typer.Option("--lr-final", help="Decay the learning rate exponentially "
                                                      "to this value at the last step (default: constant).")]
    = None,
    fresh_consistency: Annotated[float, typer.Option("--fresh-consistency", help="Std of fresh points near the "
                                                     "batch for an extra |F - M|^2 term (0: the paper's loss).")]
    = 0.0,
    lam: Annotated[float, typer.Option("--lambda", help="Weight of the gradient-matching term (the paper: 1; "
                                       "3e-4 measured better here, see README).")] = 3e-4,
    batch: Annotated[int, typer.Option("--batch", help="Points per step.")] = 4096,
    pool_size: Annotated[int, typer.Option("--pool-size", help="Points whose targets are computed once.")]
    = 2**18,
    k: Annotated[int, typer.Option("--k", help="Samples per target point.")] = 64,
    sampler: SamplerOpt = "shared",
    mesh: Annotated[Optional[Path], typer.Option("--mesh", help="Judge ensemble members by AD normal error "
                                                 "against this mesh (else by agreement with M's "
                                                 "polynomial-fit normals).")] = None,
    eval_points: Annotated[int, typer.Option("--eval-points", help="Ground-truth points for --mesh.")] = 8192,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="Write a PNG of each member's AD normal error "
                                                 "against wall time.")] = None,
    resume: ResumeOpt = False,
    save_every: SaveEveryOpt = 100,
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    compile_field: Annotated[bool, typer.Option("--compile", help="Evaluate the frozen field M through "
                                                "torch.compile for the pool, the targets and the judge (about 4x "
                                                "faster there, after a one-off ~20 s compilation); the "
                                                "double-backward steps stay eager.")] = False,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Fine-tune a field so that its own autodiff normals become accurate.

    Loss |F - M|^2 + lambda ||grad_AD F - grad_hat M||^2 with M the frozen input field
    and grad_hat its polynomial-fit (or FD) gradient, computed once for a pool of points.
    """
    from hnf_cli.fields.checkpoint import load_checkpoint, save_checkpoint
    from hnf_cli.io.outputs import check_output_path
    from hnf_cli.training.finetune import FinetuneConfig, finetuned_checkpoint
    from hnf_cli.training.finetune import finetune as run_finetune

    def floats(text: str, name: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise HnfUsageError(f"{name} must be comma-separated numbers, got {text!r}") from None
        if not values:
            raise HnfUsageError(f"{name} is empty")
        return values

    if sigma is not None and sigmas is not None:
        raise HnfUsageError("give --sigma or --sigmas, not both")
    member_sigmas = floats(sigmas, "--sigmas") if sigmas else ((sigma,) if sigma is not None else (1e-2,))
    member_hs = floats(hs, "--hs") if hs else (2 / 128,)
    started = time.perf_counter()
    check_seed(seed)
    config = FinetuneConfig(sigmas=member_sigmas, target=target, hs=member_hs, steps=steps, lr=lr,
                            lr_final=lr_final, lam=lam, fresh_consistency=fresh_consistency, batch=batch,
                            pool_size=pool_size, k=k, sampler=sampler,
                            seed=seed).validated()
    check_output_path(output, force)
    if plot is not None:
        check_output_path(plot, force)
    torch_device = resolve_device(device)
    parent = load_checkpoint(checkpoint, torch_device)
    state = _resume_state_path(output, resume, save_every, quiet)
    settings = {"parent_sha256": parent.sha256, "mesh": None if mesh is None else str(mesh),
                "eval_points": eval_points, "device": str(torch_device)}
    reference = _load_truth(parent, mesh, eval_points, seed, torch_device, quiet) if mesh is not None else None
    members = len(config.members)
    with progress_bar("fine-tuning", members * config.steps, enabled=not quiet,
                      extra="loss {task.fields[loss]:.3e}") as update:
        def progress(member: int, step: int, value_term: float, gradient_term: float) -> None:
            if step % 5 == 0 or step == config.steps:
                update(member * config.steps + step, loss=value_term + config.lam * gradient_term)

        result = run_finetune(parent, config, reference=reference, progress=progress,
                              status=None if quiet else (lambda msg: stderr.print(f"[dim]{msg}[/]")),
                              state_path=state, save_every=save_every, settings=settings,
                              compile_field=compile_field)
    sha = save_checkpoint(finetuned_checkpoint(result, parent), output, force=force)
    _finish_resume_state(state)
    summary = result.to_dict()
    report = {"output": str(output), "sha256": sha, "parent": str(checkpoint), "parent_sha256": parent.sha256,
              "target": result.target, "chosen": {result.parameter: result.value}, "criterion": result.criterion,
              "ad_angle_before_deg": result.pre_error, "ad_angle_after_deg": result.error,
              "improved": result.improved, "seconds": result.seconds,
              "total_seconds": time.perf_counter() - started,
              "members": [{m["parameter"]: m["value"], "ad_angle_deg": m["error"], "seconds": m["seconds"],
                           "seconds_per_step": m["seconds_per_step"], "curve": m["curve"]}
                          for m in summary["members"]]}
    if plot is not None:
        from hnf_cli.training.finetune import plot_accuracy_vs_time

        plot_accuracy_vs_time(result, plot, force=force)
        report["plot"] = str(plot)
    if not result.improved:
        stderr.print("[yellow]warning:[/] the fine-tuned field's autodiff normals are not better than the "
                     "input's; try more --steps or a lower --lr", highlight=False, soft_wrap=True)
    emit_report(report, as_json=as_json, title="hnf finetune")


def _load_truth(ckpt, mesh: Path, n_points: int, seed: int, device, quiet: bool):
    """Cached mesh ground truth, mapped to the field's frame."""
    from hnf_cli.evaluation.evaluate import ground_truth_in_field
    from hnf_cli.evaluation.ground_truth import cached_mesh_ground_truth

    if n_points < 1:
        raise HnfUsageError(f"--eval-points must be positive, got {n_points}")
    check_memory(f"--eval-points {n_points}", n_points * _BYTES_PER_TRUTH_POINT, "use fewer --eval-points")
    _check_reference_mesh(mesh)
    _warn_if_other_mesh(ckpt, mesh)
    with stderr.status("mesh ground truth", spinner="dots") if not quiet else nullcontext():
        truth = cached_mesh_ground_truth(mesh, n_samples=n_points, seed=seed)
    return ground_truth_in_field(ckpt, truth, device)


def _prepare_mesh_job(checkpoint: Path, mesh: Path, outputs: tuple[Path, ...], force: bool, device: str,
                      eval_points: int, seed: int, quiet: bool, compile_field: bool = False):
    """Checks and loading shared by evaluate and sweep-sigma: (checkpoint, truth, device)."""
    from hnf_cli.fields.checkpoint import load_checkpoint
    from hnf_cli.io.outputs import check_output_path

    for path in outputs:
        check_output_path(path, force)
    if not mesh.exists():
        raise HnfFileNotFoundError(f"mesh {mesh} does not exist; check the path")
    torch_device = resolve_device(device)
    ckpt = _maybe_compiled(load_checkpoint(checkpoint, torch_device), compile_field)
    return ckpt, _load_truth(ckpt, mesh, eval_points, seed, torch_device, quiet), torch_device


EvalPointsOpt = Annotated[int, typer.Option("--eval-points", help="Ground-truth surface samples (the paper: "
                                            "2^18).")]


@app.command()
@handle_errors
def evaluate(
    checkpoint: Annotated[Path, typer.Argument(help="Field checkpoint.")],
    mesh: Annotated[Path, typer.Option("--mesh", help="Reference mesh (ground-truth normals and curvature).")],
    methods: Annotated[str, typer.Option("--methods", help="Comma-separated normal operators: ad, fd, gad, sfd, "
                                         "sfd256, polyfit.")] = "ad,fd,gad,sfd,sfd256,polyfit",
    curvature_methods: Annotated[str, typer.Option("--curvature-methods", help="Mean-curvature operators: fd, "
                                                   "polyfit (empty for none).")] = "fd,polyfit",
    sigma: Annotated[float, typer.Option("--sigma", help="polyfit sigma for normals.")] = 1e-2,
    gad_sigma: Annotated[float, typer.Option("--gad-sigma", help="GAD sigma.")] = 5e-3,
    h: Annotated[float, typer.Option("--h", help="FD step for normals.")] = 2 / 128,
    sfd_h: Annotated[float, typer.Option("--sfd-h", help="SFD step.")] = 2 / 128,
    curvature_sigma: Annotated[float, typer.Option("--curvature-sigma", help="polyfit sigma for curvature.")]
    = 1e-2,
    curvature_h: Annotated[float, typer.Option("--curvature-h", help="FD step for curvature.")] = 2 / 64,
    k: KOpt = 256,
    sampler: SamplerOpt = "iid",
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
    compile_field: CompileOpt = False,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Accuracy of each operator against a mesh's ground truth, with timings.

    Normals: L2, mean angle, AA@1, AA@2; mean curvature: RRE; the field's surface:
    Chamfer distance and F-score of its marching-cubes mesh.
    """
    from rich.table import Table

    from hnf_cli.evaluation.evaluate import MethodSettings, evaluate_methods, markdown_table, settings_dict
    from hnf_cli.io.outputs import write_json_report
    from hnf_cli.operators.methods import MESH_CURVATURE_METHODS, check_fit_k, parse_methods
    from hnf_cli.query import OperatorOptions, check_options

    method_list = parse_methods(methods)
    curv_list = parse_methods(curvature_methods, MESH_CURVATURE_METHODS) if curvature_methods.strip() else []
    from hnf_cli.evaluation.sweep import SIGMA_GRID
    from hnf_cli.query import check_length

    for name, value in (("--sigma", sigma), ("--gad-sigma", gad_sigma), ("--h", h), ("--sfd-h", sfd_h),
                        ("--curvature-sigma", curvature_sigma), ("--curvature-h", curvature_h)):
        check_length(name, value, upper=max(SIGMA_GRID))  # whatever `sweep-sigma` may choose
    require_positive("--fscore-tau", fscore_tau)
    check_options(OperatorOptions(k=k, sampler=sampler, degree=degree, chunk=chunk, seed=seed))
    check_seed(seed)
    if mc_resolution < 8:
        raise HnfUsageError(f"--mc-resolution must be at least 8, got {mc_resolution}")
    if surface:
        check_memory(f"--mc-resolution {mc_resolution}", mc_resolution**3 * _BYTES_PER_VOXEL,
                     "use a lower --mc-resolution (256 is the default) or --no-surface")
    if "polyfit" in method_list or "polyfit" in curv_list or "gad" in method_list:
        check_fit_k(k, 2 if "polyfit" in curv_list or degree == 2 else 1, option="--k")
    out = output if output is not None else Path(f"{checkpoint.stem}-eval.json")
    md_path = out.with_suffix(".md")
    started = time.perf_counter()
    ckpt, truth, torch_device = _prepare_mesh_job(checkpoint, mesh, (out, md_path), force, device, eval_points,
                                                  seed, quiet, compile_field)
    settings = MethodSettings(polyfit_sigma=sigma, gad_sigma=gad_sigma, fd_h=h, sfd_h=sfd_h,
                              curvature_sigma=curvature_sigma, curvature_h=curvature_h, k=k, sampler=sampler,
                              degree=degree, seed=seed, chunk=chunk)
    n_tasks = len(method_list) + len(curv_list)
    with progress_bar("evaluate", n_tasks * len(truth.points), enabled=not quiet) as update:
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
        with stderr.status("marching cubes, Chamfer and F-score", spinner="dots") if not quiet else nullcontext():
            report["surface"] = surface_metrics(ckpt.field, ref, faces, resolution=mc_resolution, tau=fscore_tau,
                                                seed=seed, device=torch_device)
    report["seconds"] = time.perf_counter() - started
    markdown = markdown_table(rows, title=f"{checkpoint.name} vs {mesh.name} ({len(truth.points)} points)")
    if surface:
        sm = report["surface"]
        markdown += (f"\nSurface (marching cubes {sm['resolution']}^3): Chamfer {sm['chamfer']:.3e}, "
                     f"F-score@{sm['tau']} {sm['fscore']:.4f} (normalised frame)\n")
    write_json_report(out, report, force=force)
    from hnf_cli.io.outputs import atomic_output

    with atomic_output(md_path, force=force) as tmp:
        tmp.write_text(markdown)
    if as_json:
        emit_report(report, as_json=True, title="")
        return
    table = Table(title=f"hnf evaluate: {checkpoint.name} vs {mesh.name} ({len(truth.points)} points)")
    for col in ("target", "method", "parameter", "L2", "Ang", "AA@1", "AA@2", "RRE", "s"):
        table.add_column(col, justify="right" if col not in ("target", "method", "parameter") else "left")
    for r in rows:
        param = "-" if r["value"] is None else f"{r['parameter']}={r['value']:.4g}"
        if r["target"] == "normals":
            cells = [f"{r['l2']:.4f}", f"{r['ang_deg']:.3f}", f"{r['aa1']:.1f}", f"{r['aa2']:.1f}", "-"]
        else:
            cells = ["-", "-", "-", "-", f"{r['rre_mean']:.4f}"]
        table.add_row(r["target"], r["method"], param, *cells, f"{r['seconds']:.1f}")
    from rich.console import Console

    Console(width=max(Console().width, 110)).print(table)
    if surface:
        sm = report["surface"]
        typer.echo(f"surface: Chamfer {sm['chamfer']:.3e}, F-score@{sm['tau']} {sm['fscore']:.4f} "
                   f"(marching cubes {sm['resolution']}^3, normalised frame)")
    typer.echo(f"report: {out} and {md_path}")


@app.command("sweep-sigma")
@handle_errors
def sweep_sigma(
    checkpoint: Annotated[Path, typer.Argument(help="Field checkpoint.")],
    mesh: Annotated[Path, typer.Option("--mesh", help="Reference mesh (ground truth).")],
    target: Annotated[str, typer.Option("--target", help="normals (criterion: mean angle) or curvature "
                                        "(criterion: mean RRE).")] = "normals",
    method: Annotated[str, typer.Option("--method", "-m", help="polyfit (sigma), fd (h), gad (sigma), sfd256 "
                                        "(h); curvature: polyfit or fd.")] = "polyfit",
    k: KOpt = 256,
    sampler: SamplerOpt = "iid",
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
    compile_field: CompileOpt = False,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print only the best value (for shell capture); "
                                        "no progress bar.")] = False,
) -> None:
    """Telescopic search of sigma (or FD's h) against a mesh's ground truth.

    Example: `sigma=$(hnf sweep-sigma bunny.ckpt --mesh bunny.obj --quiet)`.
    """
    from hnf_cli.evaluation.evaluate import MethodSettings, evaluate_curvature, evaluate_normals, settings_dict
    from hnf_cli.evaluation.sweep import H_GRID, SIGMA_GRID, plot_sweep, telescopic_search
    from hnf_cli.io.outputs import atomic_output, write_json_report
    from hnf_cli.operators.methods import MESH_CURVATURE_METHODS, METHODS, SWEPT_NORMAL_METHODS, check_fit_k
    from hnf_cli.query import OperatorOptions, check_options

    if target not in ("normals", "curvature"):
        raise HnfUsageError(f"unknown --target {target!r}; choose normals or curvature")
    allowed = SWEPT_NORMAL_METHODS if target == "normals" else MESH_CURVATURE_METHODS
    if method not in allowed:
        raise HnfUsageError(f"--method {method!r} cannot be swept for {target}; choose one of {', '.join(allowed)}")
    if fine < 0:
        raise HnfUsageError(f"--fine must be >= 0, got {fine}")
    check_options(OperatorOptions(k=k, sampler=sampler, degree=degree, chunk=chunk, seed=seed))
    check_seed(seed)
    if method in ("polyfit", "gad"):
        check_fit_k(k, 2 if target == "curvature" or degree == 2 else 1, option="--k")
    out = output if output is not None else Path(f"{checkpoint.stem}-sweep-{target}-{method}.json")
    png = out.with_suffix(".png")
    started = time.perf_counter()
    ckpt, truth, torch_device = _prepare_mesh_job(checkpoint, mesh, (out, png), force, device, eval_points, seed,
                                                  True, compile_field)
    settings = MethodSettings(k=k, sampler=sampler, degree=degree, seed=seed, chunk=chunk)
    criterion = "ang_deg" if target == "normals" else "rre_mean"
    evaluate_one = evaluate_normals if target == "normals" else evaluate_curvature
    rows = []

    def objective(value: float) -> float:
        row = evaluate_one(ckpt.field, truth, method, value, settings)
        rows.append(row)
        return row[criterion]

    grid = SIGMA_GRID if METHODS[method].parameter == "sigma" else H_GRID
    with progress_bar(f"sweep {METHODS[method].parameter}", len(grid) + fine, enabled=not quiet) as update:
        result = telescopic_search(objective, grid, fine=fine, progress=lambda done, total: update(done))
    report = {"checkpoint": str(checkpoint), "checkpoint_sha256": ckpt.sha256, "mesh": str(mesh),
              "target": target, "method": method, "parameter": METHODS[method].parameter, "criterion": criterion,
              "best": result.best, "best_score": result.best_score, "bracket": result.bracket,
              "coarse_grid": list(grid), "curve": [{"value": v, "score": sc} for v, sc in result.curve],
              "rows": rows, "eval_points": len(truth.points), "settings": settings_dict(settings),
              "seconds": time.perf_counter() - started}
    write_json_report(out, report, force=force)
    with atomic_output(png, force=force) as tmp:
        plot_sweep(result, str(tmp), xlabel=f"{METHODS[method].parameter} (normalised frame)",
                   ylabel="mean angle error (deg)" if target == "normals" else "mean RRE",
                   title=f"{checkpoint.stem}: {method} {target}")
    if quiet:
        typer.echo(f"{result.best:.6g}")
    elif as_json:
        emit_report(report, as_json=True, title="")
    else:
        typer.echo(f"best {METHODS[method].parameter} = {result.best:.6g} ({criterion} {result.best_score:.4g}); "
                   f"curve: {out}, plot: {png}")


def main(argv: list[str] | None = None) -> int:
    """Console entry point: Typer usage errors become one line and exit code 2."""
    from typer import Abort
    from typer.main import get_command

    try:
        from typer._click.exceptions import ClickException
    except ImportError:  # typer releases before 0.24 depend on click itself
        from click.exceptions import ClickException  # type: ignore[no-redef]

    from hnf_cli.cli_support import INTERRUPTED_MESSAGE, TERMINATED_MESSAGE, Terminated, sigterm_as_exception

    command = get_command(app)
    try:
        with sigterm_as_exception():  # SIGTERM cleans up like Ctrl-C (exit 143), not a hard kill
            result = command.main(args=argv if argv is not None else sys.argv[1:], prog_name="hnf",
                                  standalone_mode=False)
    except ClickException as exc:
        hint = f" (see `{exc.ctx.command_path} --help`)" if getattr(exc, "ctx", None) is not None else ""
        fail(f"{exc.format_message()}{hint}", exc.exit_code)
    except Abort as exc:  # click turns an interrupt outside a command (while parsing) into Abort
        terminated = isinstance(exc.__cause__, Terminated)
        fail(TERMINATED_MESSAGE if terminated else INTERRUPTED_MESSAGE, 143 if terminated else 130)
    except Terminated:
        fail(TERMINATED_MESSAGE, 143)
    except KeyboardInterrupt:
        fail(INTERRUPTED_MESSAGE, 130)
    return result if isinstance(result, int) else 0


from hnf_cli.cli_render import render  # noqa: E402

app.command("render")(render)


if __name__ == "__main__":
    raise SystemExit(main())
