"""Fit a hybrid field to a signed distance function (the ``hnf train`` job)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.field import HybridField
from hnf_cli.geometry.sdf_samples import SdfPool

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

    def validated(self) -> TrainConfig:
        for name in ("steps", "batch", "pool_size", "holdout"):
            if getattr(self, name) <= 0:
                raise HnfUsageError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        for name in ("lr", "lr_final"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise HnfUsageError(f"--{name.replace('_', '-')} must be a positive number, got {value}")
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


def train_sdf(field: HybridField, pool: SdfPool, config: TrainConfig,
              progress: ProgressFn | None = None) -> dict[str, Any]:
    """Fit ``field`` to ``pool`` with MSE and Adam; return the training summary."""
    config = config.validated()
    device = next(field.parameters()).device
    pool = pool.to(device)
    optimizer = make_adam(list(field.parameters()), config.lr, device)
    decay = (config.lr_final / config.lr) ** (1.0 / max(config.steps - 1, 1))
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=decay)
    generator = torch.Generator(device=device).manual_seed(config.seed + 1)
    field.train()
    losses: list[float] = []
    start = time.perf_counter()
    for step in range(config.steps):
        idx = torch.randint(len(pool.points), (config.batch,), generator=generator, device=device)
        loss = torch.mean((field(pool.points[idx]) - pool.sdf[idx]) ** 2)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
        value = float(loss.detach())
        losses.append(value)
        if not math.isfinite(value):
            raise HnfUsageError(f"training diverged at step {step} (loss {value}); lower --lr")
        if progress is not None:
            progress(step + 1, value)
    seconds = time.perf_counter() - start
    field.eval()
    tail = losses[-min(10, len(losses)):]
    return {
        "config": asdict(config),
        "seconds": seconds,
        "steps_per_second": config.steps / seconds,
        "final_loss": sum(tail) / len(tail),
        "sdf_mae_holdout": holdout_error(field, pool),
    }
