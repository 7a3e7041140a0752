"""Fine-tune a pre-trained hybrid field so that its autodiff gradient is accurate
(paper section 3.3 and appendix A.4; the ``hnf finetune`` job).

Given the frozen pre-trained field ``M``, each ensemble member ``F`` starts as a copy of
``M`` and minimises (eq. 3)::

    |F(x) - M(x)|^2 + lam * ||grad_AD F(x) - g_hat(x)||^2

with ``g_hat`` the polynomial-fit (or central-difference) gradient of ``M``; by default the
value term weighs ``1 + surface_weight`` at the pool's points on M's zero level set, which
holds F's surface on M's, every batch point is moved by a fresh ``jitter`` offset (its
targets carried along to first order), the learning rate ramps up over ``warmup`` steps
and the member ends as the exponential average of its weights (``weight_average``).  ``M`` is
frozen, so the targets are computed once per member, on a pool of points drawn from M's
own surface "as in training" (no mesh needed); batches are then drawn from that pool.
One member is trained per sigma (or FD step h); the best one is kept, judged by the
mean angle of its AD normals against either a reference (``"mesh"``: ground-truth
normals) or, without one, the polynomial-fit normals of ``M`` on held-out level-set
points (``"polyfit-agreement"``: Sobol sampler, k = 256, one fixed sigma for all members).

The pre-trained field passed in is never modified: everything works on deep copies.
"""

from __future__ import annotations

import copy
import math
import statistics
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.fields.checkpoint import Checkpoint
from hnf_cli.fields.compile_policy import PROBE_STEPS
from hnf_cli.geometry.sdf_samples import mix_counts
from hnf_cli.methods import check_length
from hnf_cli.operators.sampling import SAMPLERS
from hnf_cli.training.finetune_data import (
    TARGETS,
    SelectionSet,
    ad_normal_error,
    compute_targets,
    field_dim,
    finetune_pool,
    positive_int,
    selection_set,
)
from hnf_cli.training.finetune_results import FinetuneResult, MemberSummary, finetuned_checkpoint, plot_accuracy_vs_time
from hnf_cli.training.losses import gradient_matching_loss
from hnf_cli.training.train import make_adam

__all__ = [
    "CRITERIA",
    "FD_STEPS",
    "TARGETS",
    "FinetuneConfig",
    "FinetuneResult",
    "MemberSummary",
    "SelectionSet",
    "ad_normal_error",
    "compute_targets",
    "finetune",
    "finetune_pool",
    "finetuned_checkpoint",
    "jittered_batch",
    "plot_accuracy_vs_time",
    "selection_set",
]

FD_STEPS: tuple[float, ...] = tuple(2 / 2**i for i in range(5, 10))
"""The paper's ensemble of FD stencil sizes, {2/2^i : 5 <= i <= 9} (normalised frame)."""

CRITERIA: tuple[str, ...] = ("mesh", "polyfit-agreement")
"""Names of the member-selection criteria (see :func:`selection_set`)."""

ProgressFn = Callable[[int, int, float, float], object]
"""``progress(member_index, step, value_term, gradient_term)``, after every step (1-based)."""
StatusFn = Callable[[str], object]
"""``status(message)``: one short line when a stage starts (pool, targets, member...)."""

@dataclass(frozen=True)
class FinetuneConfig:
    """Settings of fine-tuning (saved in the fine-tuned checkpoint's training summary)."""

    sigmas: tuple[float, ...] = (1e-2,)
    """Ensemble of polynomial-fit widths, one member each (normalised units; the paper
    ensembled over [1e-3, 1e-2]). Used when ``target`` is ``polyfit``; its median is
    also the judge's sigma unless ``judge_sigma`` is set."""
    target: str = "polyfit"
    """Operator of the target gradients: ``polyfit`` (local linear fit of M) or ``fd``
    (central differences of M, one member per step in ``hs``)."""
    hs: tuple[float, ...] = (2 / 128,)
    """Ensemble of FD steps for ``target = fd`` (the paper: :data:`FD_STEPS`)."""
    steps: int = 600
    """Adam steps per member (the paper: 4000 on a GPU). 600 with the ramp and the weight
    average; 1000 plain steps were worse than 400 on the bunny (the error wanders)."""
    lr: float = 2e-3
    """Adam learning rate (the paper's, constant)."""
    lr_final: float | None = None
    """Learning rate at the last step, reached by exponential decay from ``lr``
    (None: constant ``lr``, as the paper)."""
    lam: float = 3e-3
    """Weight of the gradient-matching term against the consistency term. The paper
    used 1, which moved the surface here. Chosen with ``surface_weight`` 10 (since raised to 100), ``warmup`` 100,
    ``weight_average`` 0.99 and 600 steps on the bunny and fandisk fields (ground-truth
    points and Chamfer samples of seed 1; Table 2 reports seed 0): AD angle ratio
    0.30 / 0.28, Chamfer +0.2 / +1.6 %; lambda 1e-2 gave 0.29 / 0.24 at +1.2 / +3.7 %
    (the variants: ``make bench-finetune``; docs/design-notes.md#fine-tuning)."""
    batch: int = 4096
    """Points per step, drawn with replacement from the pool."""
    pool_size: int = 2**18
    """Pool points (and targets) per member: 1/2 on M's zero level set, 3/8 near it,
    1/8 uniform in the cube. On the cow at lambda 1e-3, 2^18 instead of 2^16 gave
    5.86 instead of 6.49 deg at the same Chamfer (+7.5 / +7.0 %)."""
    k: int = 64
    """Samples per query of the polynomial-fit targets."""
    sampler: str = "shared"
    """Sampler of the polynomial-fit targets: ``shared`` (one Sobol stencil; the fit
    is a matrix product), ``sobol`` or ``iid``."""
    seed: int = 0
    """Seeds the pool, the selection points, the target samplers and the batches
    (every member sees the same batch indices)."""
    holdout: int = 4096
    """Held-out points on M's zero level set for the ``polyfit-agreement`` criterion."""
    judge_sigma: float | None = None
    """Sigma of the ``polyfit-agreement`` judge (None: the median of ``sigmas``)."""
    judge_k: int = 256
    """Samples per query of the judge's polynomial fit (Sobol sampler)."""
    eval_every: int | None = None
    """Steps between points of each member's accuracy-vs-time curve (None:
    ``max(1, steps // 10)``)."""
    curve_points: int = 4096
    """Selection points used for the curve (the first ones); the final member error
    uses the whole selection set."""
    fresh_consistency: float = 0.0
    """Std (normalised units) of fresh points for an extra consistency term: each step,
    the batch's pool points plus N(0, std^2) noise, with |F - M|^2 on them (M's values
    by a plain forward pass). 0: off (the paper's loss). Hash collisions make a change
    at the pool points move the field elsewhere; fresh points anchor the surface there."""
    warmup: int = 100
    """Steps over which the learning rate ramps linearly up to ``lr`` (0: none, the paper's).
    Adam with instant-ngp's eps moves every touched table entry by about ``lr`` at the first
    steps, whatever its gradient: without a ramp the AD error first rises several-fold."""
    weight_average: float = 0.99
    """Decay of an exponential moving average of the member's weights, updated after every
    step; the member ends as (and its curve judges) the average (0: off, the last
    iterate). Adam's steps leave the AD error wandering by a few tenths of a degree from
    step to step; the average smooths that out."""
    surface_weight: float = 100.0
    """Extra weight of the value term at the pool's points on M's zero level set: there
    the term is ``(1 + surface_weight) |F|^2``, which holds F's zero level set on M's
    (0: the paper's loss; a pool passed in by the caller has no such points). 100 since
    2026-12-17: chosen on the rocker-arm and cheburashka fields (seed-1 points and Chamfer
    samples; Table 2 reports seed 0), where 10 moved the surface +4.0 / +3.8 % in Chamfer,
    30 +2.4 / +1.6 % and 100 +1.0 / +0.6 %, at AD angle ratios 0.25 / 0.33, 0.25 / 0.34 and
    0.28 / 0.39: the surface held, at some cost in angle."""
    jitter: float = 2e-3
    """Std (normalised units) of a fresh Gaussian offset added to every batch point at every
    step, its targets carried by a first-order step from the pool point's (value
    ``M(x) + g_hat(x) . delta``, gradient ``g_hat(x)``; see :func:`jittered_batch`). The
    pool's 2^18 points leave the hash grid free between them: without jitter the fine-tuned
    AD normals are 0.5-1.5 degrees closer to their targets at pool points than at fresh
    level-set points (``benchmarks/bench_finetune_targets.py``). 0: off, the paper's fixed
    pool. 2e-3 since 2026-12-18: chosen on the rocker-arm and cheburashka fields (seed-1
    points and Chamfer samples, Table 2 reports seed 0), AD angle ratio 0.279 -> 0.248 and
    0.394 -> 0.358, Chamfer +1.0 -> +0.7 % and +0.6 -> +0.4 %; 5e-3 moved the surface more
    (+1.6 % on cheburashka, ratio 0.405)."""
    freeze_mlp: bool = False
    """Train the grid only, holding M's MLP (a field with ``grid_parameters``/``mlp_parameters``,
    e.g. :class:`~hnf_cli.fields.field.HybridField`). False: every parameter, the paper's."""

    @property
    def parameter(self) -> str:
        """Name of the ensemble's length parameter: ``sigma`` or ``h``."""
        return "sigma" if self.target == "polyfit" else "h"

    @property
    def members(self) -> tuple[float, ...]:
        """The ensemble's parameter values, one per member."""
        return tuple(self.sigmas if self.target == "polyfit" else self.hs)

    @property
    def judge(self) -> float:
        """Sigma of the ``polyfit-agreement`` judge."""
        return float(self.judge_sigma) if self.judge_sigma is not None else float(statistics.median(self.sigmas))

    @property
    def curve_every(self) -> int:
        return self.eval_every if self.eval_every is not None else max(1, self.steps // 10)

    def validated(self) -> FinetuneConfig:
        """Return a checked copy (sequences as tuples of floats); raise HnfUsageError."""
        if self.target not in TARGETS:
            raise HnfUsageError(f"unknown fine-tuning target {self.target!r}; choose one of: {', '.join(TARGETS)}")
        sigmas = _lengths(self.sigmas, "--sigmas")
        hs = _lengths(self.hs, "--hs")
        for name in ("steps", "batch", "pool_size", "k", "holdout", "judge_k", "curve_points"):
            positive_int(getattr(self, name), name)
        if self.eval_every is not None:
            positive_int(self.eval_every, "eval_every")
        if isinstance(self.warmup, bool) or not isinstance(self.warmup, (int, np.integer)) or self.warmup < 0:
            raise HnfUsageError(f"--warmup must be an integer >= 0, got {self.warmup!r}")
        if not (isinstance(self.weight_average, (int, float)) and 0 <= self.weight_average < 1):
            raise HnfUsageError(f"--weight-average must be in [0, 1), got {self.weight_average!r}")
        if not (isinstance(self.surface_weight, (int, float)) and math.isfinite(self.surface_weight)
                and self.surface_weight >= 0):
            raise HnfUsageError(f"--surface-weight must be a number >= 0, got {self.surface_weight!r}")
        if not (isinstance(self.jitter, (int, float)) and math.isfinite(self.jitter) and 0 <= self.jitter <= 0.1):
            raise HnfUsageError(f"--jitter must be a number in [0, 0.1], got {self.jitter!r}")
        if not (math.isfinite(self.fresh_consistency) and 0 <= self.fresh_consistency <= 1):
            raise HnfUsageError(f"--fresh-consistency must be in [0, 1], got {self.fresh_consistency!r}")
        if not isinstance(self.freeze_mlp, bool):
            raise HnfUsageError(f"freeze_mlp must be True or False, got {self.freeze_mlp!r}")
        if self.lr_final is not None and not (isinstance(self.lr_final, (int, float))
                                              and math.isfinite(self.lr_final) and self.lr_final > 0):
            raise HnfUsageError(f"--lr-final must be a positive number, got {self.lr_final!r}")
        for name in ("lr", "lam"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise HnfUsageError(f"--{name} must be a positive number, got {value!r}")
        if self.judge_sigma is not None:
            _lengths((self.judge_sigma,), "--judge-sigma")
        if self.sampler not in SAMPLERS:
            raise HnfUsageError(f"unknown sampler {self.sampler!r}; choose one of: {', '.join(SAMPLERS)}")
        if self.k <= 4 or self.judge_k <= 4:
            raise HnfUsageError(f"k must exceed the 4 coefficients of a linear fit in 3D, got k={self.k}, "
                                f"judge_k={self.judge_k}")
        if isinstance(self.seed, bool) or int(self.seed) != self.seed:
            raise HnfUsageError(f"--seed must be an integer, got {self.seed!r}")
        return replace(self, sigmas=sigmas, hs=hs)


def _lengths(values: Iterable[float] | float, name: str) -> tuple[float, ...]:
    if isinstance(values, (int, float)):
        values = (values,)
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise HnfUsageError(f"{name} must be numbers, got {values!r}") from None
    if not out:
        raise HnfUsageError(f"{name} needs at least one value")
    bad = [v for v in out if not (math.isfinite(v) and 0 < v <= 1)]
    if bad:
        raise HnfUsageError(f"{name} values must be in (0, 1] (normalised frame: the field's cube is [-1, 1]), "
                            f"got {bad[0]!r}")
    for value in out:
        check_length(name, value)  # the floor where float32 coordinates stop resolving the samples
    return out


# ------------------------------------------------------------------------- driver


def _tail(values: list[float]) -> float:
    if not values:
        return math.nan
    tail = values[-min(10, len(values)):]
    return sum(tail) / len(tail)


def _train_member(frozen: torch.nn.Module, index: int, value: float, pool: torch.Tensor,
                  selection: SelectionSet, curve_start: float, config: FinetuneConfig,
                  device: torch.device, progress: ProgressFn | None, status: StatusFn | None,
                  resume: dict[str, Any] | None = None,
                  save: Callable[[dict[str, Any]], None] | None = None, save_every: int = 0,
                  evaluator: torch.nn.Module | None = None, compile_steps: bool | str = False,
                  value_weights: torch.Tensor | None = None
                  ) -> tuple[MemberSummary, torch.nn.Module | None]:
    evaluator = frozen if evaluator is None else evaluator  # M's gradient-free evaluations
    clock = time.perf_counter()
    if status is not None:
        status(f"member {index + 1}/{len(config.members)}: targets ({config.parameter} = {value:g})")
    values, grads = compute_targets(evaluator, pool, target=config.target, value=value, k=config.k,
                                    sampler=config.sampler, seed=config.seed)
    targets_seconds = time.perf_counter() - clock
    model = copy.deepcopy(frozen).requires_grad_(True).train()
    trained: torch.nn.Module = model  # what the loss calls: compiled (first-order backward) or the module
    if compile_steps is True:
        from hnf_cli.fields.compiled import compile_field

        trained = compile_field(model, training=True, device=device)
    step_times: list[float] = []
    step_plan: Any = None
    if config.freeze_mlp:
        model.requires_grad_(False)
        for parameter in model.grid_parameters():
            parameter.requires_grad_(True)
    optimizer = make_adam([p for p in model.parameters() if p.requires_grad], config.lr, device)
    decay = 1.0 if config.lr_final is None else (config.lr_final / config.lr) ** (1.0 / max(config.steps - 1, 1))
    warmup = config.warmup
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda i: decay ** i * (min(1.0, (i + 1) / warmup) if warmup > 0 else 1.0))
    generator = torch.Generator(device=device).manual_seed(config.seed)
    curve: list[tuple[float, int, float]] = [(targets_seconds, 0, curve_start)]
    value_terms: list[float] = []
    gradient_terms: list[float] = []
    totals: list[float] = []
    train_seconds = 0.0
    diverged = False
    first_step = 1
    parameters = list(model.parameters())
    average = [p.detach().clone() for p in parameters] if config.weight_average > 0 else None
    if resume is not None:
        model.load_state_dict(resume["model"])
        optimizer.load_state_dict(resume["optimizer"])
        scheduler.load_state_dict(resume["scheduler"])
        generator.set_state(resume["generator"])
        curve = [tuple(c) for c in resume["curve"]]
        value_terms, gradient_terms, totals = resume["value_terms"], resume["gradient_terms"], resume["totals"]
        train_seconds, first_step = resume["train_seconds"], resume["step"] + 1
        if average is not None:
            for kept, saved in zip(average, resume["average"]):
                kept.copy_(saved)
        if progress is not None:
            progress(index, resume["step"], value_terms[-1], gradient_terms[-1])
    if status is not None:
        status(f"member {index + 1}/{len(config.members)}: training {config.steps} steps"
               + (f" from step {first_step}" if first_step > 1 else ""))
    for step in range(first_step, config.steps + 1):
        tick = time.perf_counter()
        idx = torch.randint(len(pool), (config.batch,), generator=generator, device=device)
        batch, batch_values = jittered_batch(pool[idx], values[idx], grads[idx], config.jitter, generator)
        total, v_term, g_term = gradient_matching_loss(trained, batch, batch_values, grads[idx], config.lam,
                                                       None if value_weights is None else value_weights[idx])
        if config.fresh_consistency > 0:
            noise = torch.randn(batch.shape, generator=generator, device=device)
            fresh = (batch + config.fresh_consistency * noise).clamp(-1, 1)
            with torch.no_grad():
                anchor = evaluator(fresh).reshape(-1)
            total = total + torch.mean((trained(fresh).reshape(-1) - anchor) ** 2)
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        scheduler.step()
        if average is not None:
            with torch.no_grad():
                torch._foreach_lerp_(average, [p.detach() for p in parameters], 1 - config.weight_average)
        t, v, g = float(total.detach()), float(v_term.detach()), float(g_term.detach())
        train_seconds += time.perf_counter() - tick
        step_times.append(time.perf_counter() - tick)
        if compile_steps == "auto" and step_plan is None and len(step_times) == PROBE_STEPS:
            # the eager steps timed, the steps ahead known: compile the rest where that pays
            from hnf_cli.fields.compile_policy import plan_training

            ahead = config.steps - step + config.steps * (len(config.members) - index - 1)
            step_plan = plan_training(model, min(step_times[1:]), ahead, device)
            if step_plan.compile:
                from hnf_cli.fields.compiled import compile_field

                trained = compile_field(model, training=True, plans={"training": step_plan}, device=device)
        totals.append(t)
        value_terms.append(v)
        gradient_terms.append(g)
        if progress is not None:
            progress(index, step, v, g)
        if not math.isfinite(t):
            diverged = True
            break
        if step % config.curve_every == 0 or step == config.steps:
            judged = _averaged_copy(model, average) if average is not None else model
            judged.eval()
            err = ad_normal_error(judged, selection, config.curve_points)["ang_deg"]
            model.train()
            curve.append((targets_seconds + train_seconds, step, err))
        if save is not None and save_every > 0 and step % save_every == 0 and step < config.steps:
            save({"step": step, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                  "scheduler": scheduler.state_dict(),
                  "generator": generator.get_state(), "curve": [list(c) for c in curve],
                  "value_terms": value_terms, "gradient_terms": gradient_terms, "totals": totals,
                  "train_seconds": train_seconds, "average": average})
    if average is not None and not diverged:
        with torch.no_grad():
            for p, kept in zip(parameters, average):
                p.copy_(kept)
    model.eval()
    if diverged:
        metrics: dict[str, Any] = {"ang_deg": math.inf}
    else:
        metrics = ad_normal_error(model, selection)
    error = float(metrics["ang_deg"])
    if not math.isfinite(error):
        diverged = True
        error = math.inf
    summary = MemberSummary(
        index=index, parameter=config.parameter, value=value, error=error, metrics=metrics,
        final_loss=_tail(totals), final_value_term=_tail(value_terms), final_gradient_term=_tail(gradient_terms),
        targets_seconds=targets_seconds, train_seconds=train_seconds, seconds=targets_seconds + train_seconds,
        seconds_per_step=train_seconds / max(len(totals), 1), curve=curve, value_terms=value_terms,
        gradient_terms=gradient_terms, diverged=diverged, steps_done=len(totals),
        compile=_steps_compile_report(compile_steps, step_plan, trained))
    return summary, (None if diverged else model)


def _steps_compile_report(compile_steps: bool | str, plan: Any, trained: torch.nn.Module) -> dict[str, Any]:
    """How a member's steps ran: compiled or eager, why, the compilation's measured seconds."""
    if compile_steps is not True and plan is None:
        return {"compiled": False, "reason": "--no-compile" if compile_steps is False else "too few steps to time"}
    entry = plan.report() if plan is not None else {"reason": "--compile"}
    entry["compiled"] = trained is not None and hasattr(trained, "compile_seconds") and trained.fallback_reason is None
    if hasattr(trained, "compile_seconds"):
        entry["compile_seconds_measured"] = round(sum(trained.compile_seconds.values()), 2)
    return entry


def jittered_batch(points: torch.Tensor, values: torch.Tensor, gradients: torch.Tensor, std: float,
                   generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Batch points moved by fresh N(0, std^2 I) offsets, with their value targets.

    The targets are smooth at the scale of their sigma (or FD step), far above ``std``, so
    the gradient target stays ``g_hat(x)`` and the value target takes one first-order
    step: ``M(x) + g_hat(x) . delta``.

    Parameters
    ----------
    points, values, gradients
        ``(B, m)`` pool points, ``(B,)`` their value targets, ``(B, m)`` their gradient
        targets (normalised frame).
    std
        Offset std in normalised units (moved points are clamped to the cube [-1, 1]^m);
        0 returns the inputs unchanged.
    generator
        Draws the offsets.

    Returns
    -------
    tuple of torch.Tensor
        ``(B, m)`` points and ``(B,)`` value targets.

    Examples
    --------
    >>> import torch
    >>> x = torch.zeros(4, 3)
    >>> g = torch.tensor([1.0, 2.0, 3.0]).expand(4, 3)
    >>> moved, v = jittered_batch(x, torch.zeros(4), g, 1e-3, torch.Generator().manual_seed(0))
    >>> torch.allclose(v, moved @ torch.tensor([1.0, 2.0, 3.0]))   # exact for a plane
    True
    """
    if std == 0:
        return points, values
    moved = (points + std * torch.randn(points.shape, generator=generator, device=points.device)).clamp(-1, 1)
    return moved, values + (gradients * (moved - points)).sum(-1)


def _averaged_copy(model: torch.nn.Module, average: list[torch.Tensor]) -> torch.nn.Module:
    """A copy of ``model`` holding the averaged weights (``average``, in ``parameters()`` order)."""
    copied = copy.deepcopy(model)
    with torch.no_grad():
        for p, kept in zip(copied.parameters(), average):
            p.copy_(kept)
    return copied


def finetune(checkpoint_or_field_m: Checkpoint | torch.nn.Module, config: FinetuneConfig | None = None, *,
             reference: Any = None, pool: torch.Tensor | None = None, progress: ProgressFn | None = None,
             status: StatusFn | None = None, state_path: str | Path | None = None, save_every: int = 0,
             settings: dict[str, Any] | None = None, compile_field: bool = False,
             compile_steps: bool | str | None = None, evaluator: torch.nn.Module | None = None) -> FinetuneResult:
    """Fine-tune an ensemble of copies of M and keep the best one.

    Parameters
    ----------
    checkpoint_or_field_m
        A :class:`~hnf_cli.fields.checkpoint.Checkpoint` or the field M itself (a torch
        module in the normalised frame). It is never modified.
    config
        :class:`FinetuneConfig` (default settings when None).
    reference
        Optional ground truth in the field's frame (``.points`` torch ``(N, m)``,
        ``.normals`` ``(N, m)``), e.g. from
        :func:`~hnf_cli.evaluation.evaluate.ground_truth_in_field`; selects members by
        their AD normal error against it (``mesh``). Without it: ``polyfit-agreement``.
    pool
        Optional ``(P, m)`` training points in the normalised frame (e.g. pixels of an
        image field, which has no zero level set); default :func:`finetune_pool`.
    progress
        ``progress(member_index, step, value_term, gradient_term)`` after every step.
    status
        ``status(message)`` when a stage starts (for spinners / logs).
    state_path, save_every, settings
        Resume support (:mod:`hnf_cli.training.resume`): continue the state saved at
        ``state_path`` by an interrupted run with the same ``settings`` and config, and
        save one every ``save_every`` steps of a member (0: never). Finished members are
        kept in it; the pool, selection set and targets are recomputed from the seed.
    compile_field
        Evaluate M through ``torch.compile`` for the pool, the targets and the judge
        (:func:`~hnf_cli.fields.compiled.compile_field`), and run the members' steps compiled
        too (the gradient-matching loss takes the closed-form gradient, so its backward is a
        first-order one). Same results to float32 rounding.
    compile_steps
        Compile the members' steps: True, False, ``"auto"`` (time :data:`~hnf_cli.fields.
        compile_policy.PROBE_STEPS` eager steps, then compile the rest where that pays:
        :func:`~hnf_cli.fields.compile_policy.plan_training`); None follows ``compile_field``.
    evaluator
        What evaluates M for the pool, the targets and the judge, e.g. M wrapped with the
        graphs that pay (:func:`~hnf_cli.jobs.common.maybe_compiled`); default M itself,
        compiled when ``compile_field``.

    Returns
    -------
    FinetuneResult
        The best member's field and the summaries of all members.

    Raises
    ------
    HnfUsageError
        Bad settings.
    HnfError
        Every member diverged, or M has no zero level set in the cube.
    """
    started = time.perf_counter()
    config = (config or FinetuneConfig()).validated()
    field_m = checkpoint_or_field_m.field if isinstance(checkpoint_or_field_m, Checkpoint) else checkpoint_or_field_m
    if not isinstance(field_m, torch.nn.Module) or next(field_m.parameters(), None) is None:
        raise HnfUsageError("fine-tuning needs a checkpoint or a torch module with parameters")
    if config.freeze_mlp and not callable(getattr(field_m, "grid_parameters", None)):
        raise HnfUsageError(f"freeze_mlp needs a field with grid_parameters(), got {type(field_m).__name__}")
    device = next(field_m.parameters()).device
    frozen = copy.deepcopy(field_m).eval().requires_grad_(False)
    if evaluator is None:
        evaluator = frozen
        if compile_field:
            from hnf_cli.fields.compiled import compile_field as wrap

            evaluator = wrap(frozen, device=device)
    value_weights = None
    if pool is None:
        if status is not None:
            status(f"sampling {config.pool_size} points on the field's surface")
        pool = finetune_pool(evaluator, config.pool_size, config.seed, device)
        if config.surface_weight > 0:
            value_weights = torch.ones(len(pool), device=device)
            value_weights[:mix_counts(len(pool))[0]] += config.surface_weight
    else:
        pool = torch.as_tensor(pool, dtype=torch.float32, device=device)
        if pool.ndim != 2 or pool.shape[1] != field_dim(frozen) or len(pool) == 0:
            raise HnfUsageError(f"pool must be a non-empty (P, {field_dim(frozen)}) array, got {tuple(pool.shape)}")
    if status is not None:
        status("preparing the selection set" + ("" if reference is not None else " (M's polyfit normals)"))
    selection = selection_set(evaluator, config, reference, device)
    pre_metrics = ad_normal_error(frozen, selection)
    curve_start = (pre_metrics["ang_deg"] if config.curve_points >= len(selection.points)
                   else ad_normal_error(frozen, selection, config.curve_points)["ang_deg"])
    setup_seconds = time.perf_counter() - started

    from hnf_cli.training.resume import check_resumed_weights, load_resume_state, save_resume_state

    members: list[MemberSummary] = []
    best_field: torch.nn.Module | None = None
    best_index = -1
    job_settings = {"config": asdict(config), **(settings or {})}
    saved = load_resume_state(state_path, "finetune", job_settings) if state_path is not None else None
    if saved is not None:
        for data in saved["done"]:
            data = dict(data, curve=[tuple(c) for c in data["curve"]])
            members.append(MemberSummary(**data))
        best_index = saved["best_index"]
        if saved["best_state"] is not None:
            best_field = copy.deepcopy(frozen)
            check_resumed_weights(saved["best_state"], best_field, state_path)
            best_field.load_state_dict(saved["best_state"])

    def saver(member_state: dict[str, Any]) -> None:
        save_resume_state(state_path, "finetune", job_settings, {
            "done": [m.to_dict(history=True) for m in members], "best_index": best_index,
            "best_state": None if best_field is None else best_field.state_dict(), "member": member_state})

    for index, value in enumerate(config.members):
        if index < len(members):
            continue  # finished before the interruption
        resume = saved["member"] if saved is not None and saved.get("member") and index == len(saved["done"]) \
            else None
        summary, model = _train_member(frozen, index, value, pool, selection, curve_start, config, device,
                                       progress, status, resume=resume,
                                       save=saver if state_path is not None else None, save_every=save_every,
                                       evaluator=evaluator,
                                       compile_steps=bool(compile_field) if compile_steps is None else compile_steps,
                                       value_weights=value_weights)
        members.append(summary)
        if model is not None and (best_index < 0 or summary.error < members[best_index].error):
            best_index, best_field = index, model
        del model
    if best_field is None:
        raise HnfError(f"every fine-tuning member diverged (lr {config.lr}, lam {config.lam}); lower --lr or --lam")
    return FinetuneResult(field=best_field, parameter=config.parameter, value=members[best_index].value,
                          best_index=best_index, members=members, criterion=selection.criterion,
                          pre_error=float(pre_metrics["ang_deg"]), pre_metrics=pre_metrics,
                          seconds=time.perf_counter() - started, setup_seconds=setup_seconds, config=config,
                          target=config.target)
