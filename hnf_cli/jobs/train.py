"""The ``hnf train`` job: fit a hybrid neural SDF to a mesh or an analytic shape, save a checkpoint."""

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
    finish_resume_state,
    resolve_device,
    resume_state_path,
)


@dataclass
class TrainReport:
    """What :func:`train_field` wrote and measured."""

    output: Path
    """The checkpoint written."""
    sha256: str
    """Its SHA-256."""
    checkpoint: Any
    """The trained :class:`~hnf_cli.fields.checkpoint.Checkpoint` (field in the normalised frame)."""
    report: dict[str, Any]
    """The report the CLI prints: output, sha256, arch, source, the training summary, total_seconds."""


def train_field(mesh: str | Path | None = None, output: str | Path = "field.ckpt", *, shape: str | None = None,
                arch: str = "ngp", dim: int = 3, steps: int = 1000, batch: int = 2**14, lr: float = 1e-2,
                lr_final: float = 1e-3, pool_size: int = 2**20, log2_table_size: int | None = None,
                eikonal: float = 0.0, fd_eikonal: float = 0.0, fd_h: float = 2 / 256,
                reg_from_step: int | None = None, reg_lambda: float = 1.0, reg_sigma: float = 1e-2,
                resume: bool = False, save_every: int = 200, seed: int = 0, device: str = "cpu",
                compile_steps: bool = False, force: bool = False, reporter: Reporter = SILENT,
                layout: str = "native") -> TrainReport:
    """Fit a field to ``mesh`` (a watertight triangle mesh) or the analytic ``shape`` and save it.

    Lengths (``fd_h``, ``reg_sigma``) are in the normalised frame [-1, 1]^dim. ``resume``
    continues from OUTPUT.resume, written every ``save_every`` steps (0: never). ``layout``
    ``tcnn`` trains tiny-cuda-nn's grid and bias-free MLP instead (:func:`~hnf_cli.fields.tcnn.tcnn_from_native`),
    which ``hnf export --format tcnn`` hands back to tiny-cuda-nn / instant-ngp.
    """
    import torch

    from hnf_cli.fields.checkpoint import Checkpoint, save_checkpoint
    from hnf_cli.fields.config import FieldConfig
    from hnf_cli.fields.field import HybridField
    from hnf_cli.io.atomic import check_output_path
    from hnf_cli.training.data import analytic_normal_error, prepare_source
    from hnf_cli.training.train import TrainConfig, train_sdf

    output = Path(output)
    check_seed(seed)
    check_output_path(output, force)
    config = TrainConfig(steps=steps, batch=batch, lr=lr, lr_final=lr_final, pool_size=pool_size, seed=seed,
                         eikonal=eikonal, fd_eikonal=fd_eikonal, fd_h=fd_h, reg_from_step=reg_from_step,
                         reg_lambda=reg_lambda, reg_sigma=reg_sigma).validated()
    overrides = {} if log2_table_size is None else {"log2_table_size": log2_table_size}
    field_config = FieldConfig.preset(arch, dim=dim, **overrides)
    if layout == "tcnn":
        from hnf_cli.fields.tcnn import tcnn_from_native

        field_config = tcnn_from_native(field_config)
    elif layout != "native":
        raise HnfUsageError(f"unknown --layout {layout!r}; choose native or tcnn")
    _check_training_memory(field_config)
    torch_device = resolve_device(device)
    state = resume_state_path(output, resume, save_every, reporter)
    started = time.perf_counter()
    with reporter.status("computing the signed-distance training pool"):
        source = prepare_source(mesh, shape, pool_size=config.pool_size, holdout=config.holdout, seed=seed,
                                dim=dim)
    pool_seconds = time.perf_counter() - started
    torch.manual_seed(seed)
    field = HybridField(field_config).to(torch_device)
    settings = {"field": field_config.to_dict(), "source": repr(sorted(source.source.items())),
                "device": str(torch_device)}
    with reporter.bar("training", config.steps, extra="loss {task.fields[loss]:.3e}") as update:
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
    finish_resume_state(state)
    report = {"output": str(output), "sha256": sha, "arch": arch, "source": source.source.get("path")
              or source.source.get("shape"), **{k: v for k, v in summary.items() if k != "config"},
              "total_seconds": time.perf_counter() - started}
    return TrainReport(output=output, sha256=sha, checkpoint=checkpoint, report=report)


def _check_training_memory(config: Any) -> None:
    """Refuse a field (a FieldConfig) whose training state would not fit the memory budget (usage error).

    Training holds the weights, their gradients and Adam's two moments: 4x the field.
    """
    from hnf_cli.fields.field import field_memory_bytes
    from hnf_cli.io.limits import memory_budget_bytes

    need, budget = 4 * field_memory_bytes(config), memory_budget_bytes()
    if need > budget:
        raise HnfUsageError(f"training a {config.arch} field with these settings needs about {need / 2**30:.1f} GiB "
                            f"(weights, gradients, Adam state), over the budget of {budget / 2**30:.1f} GiB; use a "
                            "smaller --log2-table-size (or raise HNF_MAX_MEMORY_MB)")
