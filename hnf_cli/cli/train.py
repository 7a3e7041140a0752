"""``hnf train``: fit a hybrid neural SDF to a mesh or an analytic shape (work:
:func:`hnf_cli.jobs.train.train_field`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from hnf_cli.cli.options import (
    Arch,
    DeviceOpt,
    ForceOpt,
    JsonOpt,
    QuietOpt,
    ResumeOpt,
    SaveEveryOpt,
    SeedOpt,
    Shape,
)
from hnf_cli.cli.support import ConsoleReporter, emit_report, handle_errors


@handle_errors
def train(
    mesh: Annotated[Optional[Path], typer.Argument(help="Watertight triangle mesh (OBJ, PLY, STL, OFF).",
                                                   show_default=False)] = None,
    output: Annotated[Path, typer.Option("--output", "-o", help="Checkpoint file to write.")] = Path("field.ckpt"),
    shape: Annotated[Optional[Shape], typer.Option("--shape", help="Train on an exact analytic SDF instead "
                                                   "of a mesh.")] = None,
    arch: Annotated[Arch, typer.Option("--arch", help="Feature grid type.")] = Arch.ngp,
    layout: Annotated[str, typer.Option("--layout", help="native (hnf's grids, biased MLP) or tcnn "
                                        "(tiny-cuda-nn's grid and bias-free MLP, for `hnf export --format "
                                        "tcnn`; ngp and dense only).")] = "native",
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
    compile_steps: Annotated[bool, typer.Option("--compile", help="Run the training steps through "
                                                "torch.compile, the losses on the gradient (--eikonal, "
                                                "--reg-from-step) included, after a one-off compilation; it "
                                                "pays mainly for --eikonal and long runs (measured in "
                                                "docs/benchmarks.md).")] = False,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Fit a hybrid neural SDF to a mesh or an analytic shape and save a checkpoint.

    Examples: `hnf train --shape torus -o torus.ckpt`, `hnf train bunny.obj -o bunny.ckpt`.
    """
    from hnf_cli.jobs.train import train_field

    result = train_field(mesh, output, shape=shape.value if shape else None, arch=arch.value, dim=dim, steps=steps,
                         batch=batch, lr=lr, lr_final=lr_final, pool_size=pool_size,
                         log2_table_size=log2_table_size, eikonal=eikonal, fd_eikonal=fd_eikonal, fd_h=fd_h,
                         reg_from_step=reg_from_step, reg_lambda=reg_lambda, reg_sigma=reg_sigma, resume=resume,
                         save_every=save_every, seed=seed, device=device, compile_steps=compile_steps, force=force,
                         reporter=ConsoleReporter(quiet), layout=layout)
    emit_report(result.report, as_json=as_json, title="hnf train")
