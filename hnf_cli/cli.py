"""The ``hnf`` command line: one thin function per subcommand (parse, progress, files).

The work itself lives in the library (fields, operators, training, evaluation, io).
"""

from __future__ import annotations

import sys
import time
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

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
