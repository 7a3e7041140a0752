"""``hnf finetune``: fine-tune a field so that its own autodiff normals become accurate (work:
:func:`hnf_cli.jobs.finetune.finetune_field`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from hnf_cli.cli.options import (
    SAMPLER_CHOICES_HELP,
    CompileOpt,
    ConfigOpt,
    DeviceOpt,
    FieldArg,
    FieldOpt,
    ForceOpt,
    FrameMeshOpt,
    FrameOpt,
    JsonOpt,
    QuietOpt,
    ReferenceOpt,
    ResumeOpt,
    SaveEveryOpt,
    SeedOpt,
    StepOpt,
    TrustCodeOpt,
    import_source,
    parse_floats,
)
from hnf_cli.cli.support import ConsoleReporter, emit_report, handle_errors
from hnf_cli.errors import HnfUsageError
from hnf_cli.methods import METHODS


@handle_errors
def finetune(
    checkpoint: FieldArg = None,
    output: Annotated[Path, typer.Option("--output", "-o", help="Fine-tuned checkpoint to write.")]
    = Path("tuned.ckpt"),
    sigma: Annotated[Optional[str], typer.Option("--sigma", help="sigma of the polynomial-fit targets "
                                                 "(normalised frame; default 0.01), or auto (opt-in: chosen "
                                                 "from the field).")] = None,
    sigmas: Annotated[Optional[str], typer.Option("--sigmas", help="Ensemble: comma-separated sigmas (the "
                                                  "paper: 1e-3 to 1e-2); the best member is kept.")] = None,
    target: Annotated[str, typer.Option("--target", help="polyfit or fd targets.")] = "polyfit",
    hs: Annotated[Optional[str], typer.Option("--hs", help="FD target steps, comma-separated (the paper: "
                                              "2/2^i, 5 <= i <= 9).")] = None,
    steps: Annotated[Optional[int], typer.Option("--steps", help="Adam steps per member (the paper: 4000; "
                                                 "default 600).")] = None,
    warmup: Annotated[Optional[int], typer.Option("--warmup", help="Steps of a linear learning-rate ramp "
                                                  "(0: none, the paper's; default 100).")] = None,
    weight_average: Annotated[Optional[float], typer.Option("--weight-average", help="Decay of an exponential "
                                                            "average of the weights, the member's result (0: the "
                                                            "last step's, the paper's; default 0.99).")] = None,
    lr: Annotated[float, typer.Option("--lr", help="Adam learning rate (the paper: 2e-3, constant).")] = 2e-3,
    lr_final: Annotated[Optional[float], typer.Option("--lr-final", help="Decay the learning rate exponentially "
                                                      "to this value at the last step (default: constant).")]
    = None,
    fresh_consistency: Annotated[float, typer.Option("--fresh-consistency", help="Std of fresh points near the "
                                                     "batch for an extra |F - M|^2 term (0: the paper's loss).")]
    = 0.0,
    lam: Annotated[Optional[float], typer.Option("--lambda", help="Weight of the gradient-matching term (the "
                                                 "paper: 1; default 3e-3, measured with --surface-weight, see "
                                                 "docs/design-notes.md).")] = None,
    surface_weight: Annotated[Optional[float], typer.Option("--surface-weight", help="Extra weight of |F|^2 at "
                                                            "the pool's points on M's surface, which holds the "
                                                            "surface in place (0: the paper's loss; default 100).")]
    = None,
    jitter: Annotated[Optional[float], typer.Option("--jitter", help="Std of a fresh offset of every batch point at "
                                                    "every step, targets carried to it by a first-order step "
                                                    "(0: the paper's fixed pool; default 2e-3).")] = None,
    freeze_mlp: Annotated[bool, typer.Option("--freeze-mlp", help="Train only the feature grid, the MLP kept as "
                                             "M's (what the image example does).")] = False,
    batch: Annotated[int, typer.Option("--batch", help="Points per step.")] = 4096,
    pool_size: Annotated[int, typer.Option("--pool-size", help="Points whose targets are computed once.")]
    = 2**18,
    k: Annotated[int, typer.Option("--k", help="Samples per target point.")] = 64,
    sampler: Annotated[str, typer.Option("--sampler", help="Sampler of the polynomial-fit targets: "
                                         + SAMPLER_CHOICES_HELP)] = "shared",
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
    config: ConfigOpt = None,
    frame: FrameOpt = None,
    frame_from_mesh: FrameMeshOpt = None,
    field: FieldOpt = None,
    trust_file_code: TrustCodeOpt = False,
    step: StepOpt = None,
    reference: ReferenceOpt = None,
    compile_field: CompileOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    quiet: QuietOpt = False,
) -> None:
    """Fine-tune a field so that its own autodiff normals become accurate.

    Loss |F - M|^2 + lambda ||grad_AD F - grad_hat M||^2 with M the frozen input field
    and grad_hat its polynomial-fit (or FD) gradient, computed once for a pool of points.
    """
    from hnf_cli.jobs.finetune import finetune_field

    if sigma is not None and sigmas is not None:
        raise HnfUsageError("give --sigma or --sigmas, not both")
    single = _sigma(sigma) if sigma is not None else METHODS["polyfit"].default
    member_sigmas = parse_floats(sigmas, "--sigmas") if sigmas else (single,)
    member_hs = parse_floats(hs, "--hs") if hs else (2 / 128,)
    if reference is not None and "auto" not in member_sigmas:
        raise HnfUsageError("--reference chooses sigma: give it with --sigma auto")
    checkpoint, source = import_source(checkpoint, config, frame, frame_from_mesh, field, trust_file_code, step)
    result = finetune_field(checkpoint, output, sigmas=member_sigmas, target=target, hs=member_hs, steps=steps, lr=lr,
                            lr_final=lr_final, fresh_consistency=fresh_consistency, lam=lam,
                            surface_weight=surface_weight, jitter=jitter, warmup=warmup,
                            weight_average=weight_average,
                            freeze_mlp=freeze_mlp, batch=batch,
                            pool_size=pool_size, k=k, sampler=sampler, mesh=mesh, eval_points=eval_points, plot=plot,
                            resume=resume, save_every=save_every, seed=seed, device=device,
                            compile_field=compile_field, force=force, reporter=ConsoleReporter(quiet), source=source,
                            reference=reference)
    emit_report(result.report, as_json=as_json, title="hnf finetune")


def _sigma(text: str) -> float | str:
    """--sigma: a number or auto."""
    from hnf_cli.operators.bandwidth import parse_sigma

    value = parse_sigma(text)
    if value == "adaptive":
        raise HnfUsageError("hnf finetune takes --sigma as a number or auto (one sigma per ensemble member)")
    return value
