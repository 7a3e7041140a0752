"""Fit a hybrid field to a signed distance function (the ``hnf train`` job)."""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.field import HybridField
from hnf_cli.geometry.sdf_samples import SdfPool
from hnf_cli.methods import check_length

ProgressFn = Callable[[int, float], None]


@dataclass(frozen=True)
class TrainConfig:
    """Settings of SDF fitting (saved in the checkpoint's training summary)."""

    steps: int = 1000
    """Optimisation steps."""
    batch: int = 2**14
    """Points per step, drawn uniformly from the pool."""
    lr: float = 1e-2
    """Initial Adam learning rate."""
    lr_final: float = 1e-3
    """Learning rate at the last step (exponential decay from ``lr``)."""
    pool_size: int = 2**20
    """Precomputed (point, SDF) samples; signed distance is computed once for all."""
    holdout: int = 2**14
    """Held-out near-surface points for the closing SDF error."""
    seed: int = 0
    """Seeds the weights, the pool and the batches."""
    eikonal: float = 0.0
    """Weight of the autodiff eikonal loss mean (|grad_AD F| - 1)^2 on each batch
    (0: off; the paper's baseline used 1e-3). Needs a double backward per step."""
    fd_eikonal: float = 0.0
    """Weight of the finite-difference eikonal loss (Neuralangelo style) on each batch
    (0: off; the paper used 1e-3). 2m extra evaluations per point, plain backward."""
    fd_h: float = 2 / 256
    """Central-difference step of the FD eikonal loss (normalised units; the paper
    swept 2/2^i, 5 <= i <= 10)."""
    reg_from_step: int | None = None
    """Warm-start regularised training (paper appendix F): MSE only for this many
    steps, then freeze a copy M of the field and continue with the gradient-matching
    loss |F - M|^2 + reg_lambda ||grad_AD F - polyfit grad M||^2. None: off. The paper
    found 0 unstable and larger values better (e.g. 40% of the steps)."""
    reg_lambda: float = 1.0
    """Weight of the gradient term of the regularised phase."""
    reg_sigma: float = 1e-2
    """Polynomial-fit width for M's target gradients (normalised units)."""
    reg_k: int = 64
    """Samples per query of M's polynomial fit (one shared Sobol stencil)."""

    def validated(self) -> TrainConfig:
        for name in ("steps", "batch", "pool_size", "holdout"):
            if getattr(self, name) <= 0:
                raise HnfUsageError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        for name in ("lr", "lr_final"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise HnfUsageError(f"--{name.replace('_', '-')} must be a positive number, got {value}")
        for name in ("eikonal", "fd_eikonal", "reg_lambda"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise HnfUsageError(f"--{name.replace('_', '-')} must be a number >= 0, got {value}")
        for name in ("fd_h", "reg_sigma"):  # lengths in the normalised frame
            check_length(f"--{name.replace('_', '-')}", getattr(self, name))
        if self.reg_from_step is not None and not 0 <= self.reg_from_step < self.steps:
            raise HnfUsageError(f"--reg-from-step must be in [0, steps) = [0, {self.steps}), "
                                f"got {self.reg_from_step}")
        if isinstance(self.reg_k, bool) or int(self.reg_k) != self.reg_k or self.reg_k < 1:
            raise HnfUsageError(f"--reg-k must be a positive integer, got {self.reg_k}")
        return self


def make_adam(params: list[torch.nn.Parameter], lr: float, device: torch.device) -> torch.optim.Adam:
    """Adam with Instant NGP's betas/eps; the fused kernel (measured 8 ms vs 94 ms for a
    plain step over the 12M-entry hash tables on this CPU) where torch offers it."""
    kwargs: dict[str, Any] = {"lr": lr, "betas": (0.9, 0.99), "eps": 1e-15}
    try:
        return torch.optim.Adam(params, fused=True, **kwargs)
    except (RuntimeError, TypeError):  # fused unsupported for this device/dtype
        return torch.optim.Adam(params, **kwargs)


@torch.no_grad()
def holdout_error(field: HybridField, pool: SdfPool, chunk: int = 2**15) -> float:
    """Mean absolute SDF error on the held-out near-surface points (normalised units)."""
    total = 0.0
    for start in range(0, len(pool.holdout_points), chunk):
        pred = field(pool.holdout_points[start:start + chunk])
        total += (pred - pool.holdout_sdf[start:start + chunk]).abs().sum().item()
    return total / len(pool.holdout_points)


REG_TARGET_POINTS = 2**16
"""Pool points whose polynomial-fit targets the regularised phase precomputes."""


@dataclass
class _RegTargets:
    """Frozen-field targets of the regularised phase, for a subset of the pool."""

    points: torch.Tensor
    values: torch.Tensor
    gradients: torch.Tensor
    seconds: float


def _regularisation_targets(field: HybridField, pool: SdfPool, config: TrainConfig) -> _RegTargets:
    """Freeze a copy M of ``field`` and compute M's values and polyfit gradients once,
    on up to :data:`REG_TARGET_POINTS` pool points (a seeded random subset)."""
    from hnf_cli.operators import polyfit_gradient

    start = time.perf_counter()
    frozen = copy.deepcopy(field).eval().requires_grad_(False)
    device = pool.points.device
    count = min(REG_TARGET_POINTS, len(pool.points))
    gen = torch.Generator().manual_seed(config.seed + 2)
    subset = torch.randperm(len(pool.points), generator=gen)[:count].to(device)
    points = pool.points[subset]
    with torch.no_grad():
        values = torch.cat([frozen(points[i:i + 2**15]) for i in range(0, count, 2**15)])
    gradients = polyfit_gradient(frozen, points, sigma=config.reg_sigma, k=config.reg_k, sampler="shared",
                                 seed=config.seed)
    return _RegTargets(points, values.detach(), gradients.detach(), time.perf_counter() - start)


def _tail_mean(values: list[float]) -> float:
    tail = values[-min(10, len(values)):]
    return sum(tail) / len(tail)


def train_sdf(field: HybridField, pool: SdfPool, config: TrainConfig,
              progress: ProgressFn | None = None, *, state_path: str | Path | None = None,
              save_every: int = 0, settings: dict[str, Any] | None = None,
              compile_steps: bool = False) -> dict[str, Any]:
    """Fit ``field`` to ``pool`` with Adam; return the training summary.

    The loss is the SDF MSE, plus ``eikonal`` x :func:`~hnf_cli.training.losses.eikonal_loss`
    and ``fd_eikonal`` x :func:`~hnf_cli.training.losses.fd_eikonal_loss` on the batch
    when those weights are > 0. With ``reg_from_step = s`` the MSE is replaced from step
    ``s`` on by the gradient-matching loss against a frozen copy of the field taken at
    step ``s`` (targets computed once, batches then drawn from those target points).
    ``progress(step, total_loss)`` is called after every step. The summary's
    ``final_losses`` holds each term's mean over its last (up to) 10 steps.

    With ``state_path``, a resume state saved there (by an interrupted run with the same
    ``settings``) is continued, and a new one is written every ``save_every`` steps
    (0: never); see :mod:`hnf_cli.training.resume`. The caller deletes it once the
    result is saved.

    ``compile_steps`` runs the forward passes through ``torch.compile``
    (:func:`~hnf_cli.fields.compiled.compile_field`; after a 20-40 s compilation, a plain SDF
    step at 2^14 points measured 0.9-1.3x eager's since the eager encoding became axis-major,
    an eikonal step 1.5x), the losses on the gradient (eikonal, gradient matching) included:
    they take the closed-form gradient (:func:`~hnf_cli.training.losses.values_and_gradient`)
    and need only a first-order backward.
    """
    from hnf_cli.training.losses import (
        eikonal_term,
        fd_eikonal_loss,
        gradient_matching_loss,
        sdf_mse,
        values_and_gradient,
    )
    from hnf_cli.training.resume import check_resumed_weights, load_resume_state, save_resume_state

    config = config.validated()
    device = next(field.parameters()).device
    if config.reg_from_step is not None and config.reg_k <= field.config.dim + 1:
        raise HnfUsageError(f"--reg-k must exceed {field.config.dim + 1} (the linear fit's coefficients), "
                            f"got {config.reg_k}")
    pool = pool.to(device)
    forward: Callable[[torch.Tensor], torch.Tensor] = field
    if compile_steps:
        from hnf_cli.fields.compiled import compile_field

        forward = compile_field(field, training=True)
    optimizer = make_adam(list(field.parameters()), config.lr, device)
    decay = (config.lr_final / config.lr) ** (1.0 / max(config.steps - 1, 1))
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=decay)
    generator = torch.Generator(device=device).manual_seed(config.seed + 1)
    field.train()
    losses: list[float] = []
    terms: dict[str, list[float]] = {}
    reg: _RegTargets | None = None
    first_step, elapsed = 0, 0.0
    job_settings = {"config": asdict(config), **(settings or {})}
    saved = load_resume_state(state_path, "train", job_settings) if state_path is not None else None
    if saved is not None:
        check_resumed_weights(saved["field"], field, state_path)
        field.load_state_dict(saved["field"])
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        generator.set_state(saved["generator"])
        losses, terms, first_step, elapsed = saved["losses"], saved["terms"], saved["step"], saved["seconds"]
        if saved.get("reg") is not None:
            reg = _RegTargets(**{k: v.to(device) if isinstance(v, torch.Tensor) else v
                                 for k, v in saved["reg"].items()})
        if progress is not None:
            progress(first_step, losses[-1] if losses else math.nan)
    start = time.perf_counter() - elapsed
    for step in range(first_step, config.steps):
        if config.reg_from_step is not None and step == config.reg_from_step:
            reg = _regularisation_targets(field, pool, config)
        parts: dict[str, torch.Tensor] = {}
        grad: torch.Tensor | None = None  # the batch's spatial gradient, where a loss needs it
        if reg is None:
            idx = torch.randint(len(pool.points), (config.batch,), generator=generator, device=device)
            points = pool.points[idx]
            if config.eikonal > 0:  # values and gradient in one closed-form pass
                values, grad = values_and_gradient(forward, points)
            else:
                values = forward(points)
            parts["mse"] = sdf_mse(values, pool.sdf[idx])
            loss = parts["mse"]
        else:
            idx = torch.randint(len(reg.points), (config.batch,), generator=generator, device=device)
            points = reg.points[idx]
            loss, parts["consistency"], parts["gradient"] = gradient_matching_loss(
                forward, points, reg.values[idx], reg.gradients[idx], config.reg_lambda)
        if config.eikonal > 0:
            parts["eikonal"] = eikonal_term(values_and_gradient(forward, points)[1] if grad is None else grad)
            loss = loss + config.eikonal * parts["eikonal"]
        if config.fd_eikonal > 0:
            parts["fd_eikonal"] = fd_eikonal_loss(forward, points, config.fd_h)
            loss = loss + config.fd_eikonal * parts["fd_eikonal"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        value = float(loss.detach())
        losses.append(value)
        for name, term in parts.items():
            terms.setdefault(name, []).append(float(term.detach()))
        if not math.isfinite(value):
            raise HnfUsageError(f"training diverged at step {step} (loss {value}); lower --lr")
        if progress is not None:
            progress(step + 1, value)
        if state_path is not None and save_every > 0 and (step + 1) % save_every == 0 and step + 1 < config.steps:
            save_resume_state(state_path, "train", job_settings, {
                "step": step + 1, "seconds": time.perf_counter() - start, "field": field.state_dict(),
                "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "generator": generator.get_state(), "losses": losses, "terms": terms,
                "reg": None if reg is None else {"points": reg.points.cpu(), "values": reg.values.cpu(),
                                                 "gradients": reg.gradients.cpu(), "seconds": reg.seconds}})
    seconds = time.perf_counter() - start
    field.eval()
    summary: dict[str, Any] = {
        "config": asdict(config),
        "seconds": seconds,
        "steps_per_second": config.steps / seconds,
        "final_loss": _tail_mean(losses),
        "sdf_mae_holdout": holdout_error(field, pool),
        "losses_used": list(terms),
        "final_losses": {name: _tail_mean(values) for name, values in terms.items()},
    }
    if reg is not None:
        summary["regularisation"] = {"from_step": config.reg_from_step, "target_points": len(reg.points),
                                     "targets_seconds": reg.seconds, "sigma": config.reg_sigma,
                                     "k": config.reg_k, "lambda": config.reg_lambda, "sampler": "shared"}
    return summary
