"""The ``hnf`` command line: one thin function per subcommand (parse, progress, files).

The work itself lives in the library (fields, operators, training, evaluation, io).
"""

from __future__ import annotations

import sys
import time
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from hnf_cli import __version__
from hnf_cli.cli_support import emit_report, fail, handle_errors, progress_bar, resolve_device, stderr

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


SeedOpt = Annotated[int, typer.Option("--seed", help="Seed for every random choice (weights, samples).")]
DeviceOpt = Annotated[str, typer.Option("--device", help="cpu, cuda or cuda:N.")]
ForceOpt = Annotated[bool, typer.Option("--force", "-f", help="Overwrite an existing output file.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print the report as JSON on stdout.")]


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
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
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

    check_output_path(output, force)
    config = TrainConfig(steps=steps, batch=batch, lr=lr, lr_final=lr_final, pool_size=pool_size,
                         seed=seed).validated()
    overrides = {} if log2_table_size is None else {"log2_table_size": log2_table_size}
    field_config = FieldConfig.preset(arch.value, dim=dim, **overrides)
    torch_device = resolve_device(device)
    started = time.perf_counter()
    with stderr.status("computing the signed-distance training pool", spinner="dots") if not quiet \
            else _nullcontext():
        source = prepare_source(mesh, shape.value if shape else None, pool_size=config.pool_size,
                                holdout=config.holdout, seed=seed, dim=dim)
    pool_seconds = time.perf_counter() - started
    torch.manual_seed(seed)
    field = HybridField(field_config).to(torch_device)
    with progress_bar("training", config.steps, enabled=not quiet, extra="loss {task.fields[loss]:.3e}") as update:
        summary = train_sdf(field, source.pool, config,
                            progress=lambda step, loss: update(step, loss=loss) if step % 10 == 0
                            or step == config.steps else None)
    summary["pool_seconds"] = pool_seconds
    summary["sdf_mae_holdout_source_units"] = summary["sdf_mae_holdout"] / source.scale
    summary["device"] = str(torch_device)
    if source.shape is not None:
        summary.update(analytic_normal_error(field, source.shape, dim=dim))
    checkpoint = Checkpoint(field=field, center=source.center, scale=source.scale,
                            source=source.source, training=summary)
    sha = save_checkpoint(checkpoint, output, force=force)
    report = {"output": str(output), "sha256": sha, "arch": arch.value, "source": source.source.get("path")
              or source.source.get("shape"), **{k: v for k, v in summary.items() if k != "config"},
              "total_seconds": time.perf_counter() - started}
    emit_report(report, as_json=as_json, title="hnf train")


MethodOpt = Annotated[str, typer.Option("--method", "-m", help="polyfit (local polynomial fit), ad "
                                         "(autodiff), fd (central differences), gad (Gaussian-averaged AD), "
                                         "sfd (stochastic FD).")]
SigmaOpt = Annotated[float, typer.Option("--sigma", help="Std of the Gaussian samples (polyfit, gad), in the "
                                         "field's normalised [-1, 1]^3 frame.")]
HOpt = Annotated[float, typer.Option("--h", help="Finite-difference step (fd, sfd), normalised frame.")]
KOpt = Annotated[int, typer.Option("--k", help="Samples per query point (polyfit, gad).")]
SamplerOpt = Annotated[str, typer.Option("--sampler", help="iid (the paper's), sobol (scrambled Sobol), or "
                                         "shared (one Sobol stencil for all queries).")]
PointsOpt = Annotated[Optional[str], typer.Option("--points", "-p", help="Query points in the mesh's frame: "
                                                  "PLY/OBJ vertices, NPY, HDF5, CSV/XYZ text, or - for stdin.")]
NOpt = Annotated[int, typer.Option("--n", help="Without --points: this many points on the field's zero level "
                                   "set.")]
ChunkOpt = Annotated[Optional[int], typer.Option("--chunk", help="Query points per chunk (default: from "
                                                 "--max-memory).")]
MemOpt = Annotated[Optional[float], typer.Option("--max-memory", help="Memory budget per chunk in MB "
                                                 "(default 512).")]


def _run_query(kind: str, checkpoint: Path, output: Optional[str], points: Optional[str], n: int,
               opts_kwargs: dict, quantity: Optional[str], device: str, force: bool, as_json: bool,
               quiet: bool, colormap: bool = True) -> None:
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
    out = output if output is not None else f"{checkpoint.stem}-{kind}.h5"
    to_stdout = out == "-"
    report_path = None if to_stdout else Path(out).with_suffix(".report.json")
    if not to_stdout:
        check_output_path(out, force)
        check_output_path(report_path, force)
    torch_device = resolve_device(device)
    ckpt = load_checkpoint(checkpoint, torch_device)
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
    chunk: ChunkOpt = None,
    max_memory: MemOpt = None,
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Surface normals of a field by the polynomial fit or a baseline operator.

    Example: `hnf normals bunny.ckpt --sigma 1e-2 -o bunny-normals.ply`.
    """
    _run_query("normals", checkpoint, output, points, n,
               dict(method=method, sigma=sigma, h=h, k=k, sampler=sampler, degree=degree, samples=samples,
                    seed=seed, chunk=chunk, max_memory_mb=max_memory), None, device, force, as_json, quiet)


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
    chunk: ChunkOpt = None,
    max_memory: MemOpt = None,
    no_color: Annotated[bool, typer.Option("--no-color", help="PLY: no colour map of the value.")] = False,
    seed: SeedOpt = 0,
    device: DeviceOpt = "cpu",
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Curvature (mean, Gaussian, principal), Laplacian or Hessian of a field.

    Sign convention: outward normal = +grad (SDF negative inside); a sphere of radius r
    has mean curvature +1/r. Values are in the mesh's units (1/length).
    """
    _run_query("curvature", checkpoint, output, points, n,
               dict(method=method, sigma=sigma, h=h, k=k, sampler=sampler, seed=seed, chunk=chunk,
                    max_memory_mb=max_memory), quantity, device, force, as_json, quiet, colormap=not no_color)


class _nullcontext:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def main(argv: list[str] | None = None) -> int:
    """Console entry point: Typer usage errors become one line and exit code 2."""
    from typer import Abort
    from typer.main import get_command

    try:
        from typer._click.exceptions import ClickException
    except ImportError:  # typer releases before 0.24 depend on click itself
        from click.exceptions import ClickException  # type: ignore[no-redef]

    command = get_command(app)
    try:
        result = command.main(args=argv if argv is not None else sys.argv[1:], prog_name="hnf",
                              standalone_mode=False)
    except ClickException as exc:
        hint = f" (see `{exc.ctx.command_path} --help`)" if getattr(exc, "ctx", None) is not None else ""
        fail(f"{exc.format_message()}{hint}", exc.exit_code)
    except Abort:
        fail("aborted", 130)
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    raise SystemExit(main())
