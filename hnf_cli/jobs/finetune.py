"""The ``hnf finetune`` job: fine-tune a field so that its own autodiff normals become accurate."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hnf_cli.errors import HnfUsageError
from hnf_cli.jobs.common import (
    SILENT,
    Reporter,
    check_seed,
    compile_report,
    evaluations_per_point,
    finish_resume_state,
    load_truth,
    maybe_compiled,
    resolve_device,
    resume_state_path,
)
from hnf_cli.methods import METHODS


@dataclass
class FinetuneReport:
    """What :func:`finetune_field` wrote and measured."""

    output: Path
    """The fine-tuned checkpoint written."""
    sha256: str
    result: Any
    """The :class:`~hnf_cli.training.finetune.FinetuneResult` (members, chosen one, errors)."""
    report: dict[str, Any]
    """The report the CLI prints: chosen parameter, AD angle before/after, members, timings."""


def finetune_field(checkpoint: str | Path, output: str | Path = "tuned.ckpt", *,
                   sigmas: tuple[float | str, ...] = (1e-2,),
                   target: str = "polyfit", hs: tuple[float, ...] = (2 / 128,), steps: int | None = None,
                   lr: float = 2e-3, warmup: int | None = None, weight_average: float | None = None,
                   lr_final: float | None = None, fresh_consistency: float = 0.0, lam: float | None = None,
                   surface_weight: float | None = None, jitter: float | None = None, freeze_mlp: bool = False,
                   batch: int = 4096, pool_size: int = 2**18, k: int = 64, sampler: str = "shared",
                   mesh: Path | None = None, eval_points: int = 8192, plot: Path | None = None,
                   resume: bool = False, save_every: int = 100, seed: int = 0, device: str = "cpu",
                   compile_field: bool | None = None, force: bool = False, reporter: Reporter = SILENT,
                   source: Any = None, reference: str | None = None) -> FinetuneReport:
    """Fine-tune the field of ``checkpoint`` (M) with loss |F - M|^2 + lam ||grad_AD F - grad_hat M||^2.

    One ensemble member per sigma (``target="polyfit"``) or FD step h (``"fd"``), lengths in
    the normalised frame (``"auto"``: the field's own choice for normals, as ``hnf normals --sigma
    auto`` with this job's k and sampler); the best member is kept, judged by AD normal error against ``mesh``
    (else by agreement with M's polynomial-fit normals). ``plot`` writes each member's error
    against wall time as a PNG. ``steps``, ``warmup``, ``weight_average``, ``lam``,
    ``surface_weight`` and ``jitter`` default (None) to
    :class:`~hnf_cli.training.finetune.FinetuneConfig`'s; ``compile_field`` None compiles M's
    evaluations and the members' steps where each repays its compilation
    (:func:`~hnf_cli.fields.compile_policy.plan_graphs`, :func:`~hnf_cli.fields.compile_policy.plan_training`).
    """
    from hnf_cli.fields.checkpoint import save_checkpoint
    from hnf_cli.interop.sources import load_source
    from hnf_cli.io.atomic import check_output_path
    from hnf_cli.training.finetune import FinetuneConfig, finetune, finetuned_checkpoint, plot_accuracy_vs_time

    output = Path(output)
    started = time.perf_counter()
    check_seed(seed)
    auto = [i for i, value in enumerate(sigmas) if value == "auto"]
    given = tuple(METHODS["polyfit"].default if value == "auto" else value for value in sigmas)
    defaults = FinetuneConfig()
    given_or_default = {name: getattr(defaults, name) if value is None else value for name, value in (
        ("steps", steps), ("warmup", warmup), ("weight_average", weight_average), ("lam", lam),
        ("surface_weight", surface_weight), ("jitter", jitter))}
    config = FinetuneConfig(sigmas=given, target=target, hs=hs, lr=lr, lr_final=lr_final,
                            fresh_consistency=fresh_consistency, freeze_mlp=freeze_mlp, batch=batch,
                            pool_size=pool_size, k=k, sampler=sampler, seed=seed, **given_or_default).validated()
    check_output_path(output, force)
    if plot is not None:
        check_output_path(plot, force)
    torch_device = resolve_device(device)
    parent = load_source(checkpoint, torch_device, options=source)
    if parent.config.layout == "external":
        raise HnfUsageError(f"hnf finetune needs a grid field (an hnf checkpoint, an instant-ngp snapshot or "
                            f"tiny-cuda-nn weights); {checkpoint} is a {parent.source.get('format')} field without "
                            "weights hnf can train")
    choice = None
    if auto and target == "polyfit":
        from dataclasses import replace

        from hnf_cli.jobs.common import choose_sigma
        from hnf_cli.methods import OperatorOptions

        opts = OperatorOptions(method="polyfit", k=k, sampler=sampler, seed=seed, sigma_mode="auto",
                               reference=reference)
        auto_opts, choice = choose_sigma(parent, opts, "normals", reporter, torch_device)
        chosen = tuple(auto_opts.sigma if i in auto else value for i, value in enumerate(config.sigmas))
        config = replace(config, sigmas=tuple(dict.fromkeys(chosen))).validated()
    state = resume_state_path(output, resume, save_every, reporter)
    settings = {"parent_sha256": parent.sha256, "mesh": None if mesh is None else str(mesh),
                "eval_points": eval_points, "device": str(torch_device)}
    reference = load_truth(parent, mesh, eval_points, seed, torch_device, reporter) if mesh is not None else None
    members = len(config.members)
    with reporter.bar("fine-tuning", members * config.steps, extra="loss {task.fields[loss]:.3e}") as update:
        def progress(member: int, step: int, value_term: float, gradient_term: float) -> None:
            if step % 5 == 0 or step == config.steps:
                update(member * config.steps + step, loss=value_term + config.lam * gradient_term)

        evaluator = maybe_compiled(parent.field.eval(), compile_field, _evaluator_work(config), torch_device)
        result = finetune(parent, config, reference=reference, progress=progress, status=reporter.note,
                          state_path=state, save_every=save_every, settings=settings, evaluator=evaluator,
                          compile_steps="auto" if compile_field is None else compile_field)
    sha = save_checkpoint(finetuned_checkpoint(result, parent), output, force=force)
    finish_resume_state(state)
    summary = result.to_dict()
    report = {"output": str(output), "sha256": sha, "parent": str(checkpoint), "parent_sha256": parent.sha256,
              "target": result.target, "chosen": {result.parameter: result.value}, "criterion": result.criterion,
              "ad_angle_before_deg": result.pre_error, "ad_angle_after_deg": result.error,
              "improved": result.improved, "seconds": result.seconds,
              "total_seconds": time.perf_counter() - started,
              "members": [{m["parameter"]: m["value"], "ad_angle_deg": m["error"], "seconds": m["seconds"],
                           "seconds_per_step": m["seconds_per_step"], "curve": m["curve"]}
                          for m in summary["members"]]}
    report["compile"] = {"targets": compile_report(evaluator),
                         "steps": [m.compile for m in result.members]}
    if choice is not None:
        report["sigma_selection"] = choice.report()
    if plot is not None:
        plot_accuracy_vs_time(result, plot, force=force)
        report["plot"] = str(plot)
    if not result.improved:
        reporter.warn("the fine-tuned field's autodiff normals are not better than the input's; try more --steps "
                      "or a lower --lr")
    return FinetuneReport(output=output, sha256=sha, result=result, report=report)


def _evaluator_work(config: Any) -> dict[str, int]:
    """Gradient-free evaluations of M: the members' targets (the bulk) and the pool's search."""
    per_point = evaluations_per_point("polyfit" if config.target == "polyfit" else "fd", k=config.k)
    return {"forward": len(config.members) * config.pool_size * per_point}
