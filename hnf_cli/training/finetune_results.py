"""What a fine-tuning run returns (:class:`FinetuneResult`, one :class:`MemberSummary` per
ensemble member), the checkpoint it makes and its accuracy-against-time plot."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from hnf_cli.fields.checkpoint import Checkpoint

if TYPE_CHECKING:
    from hnf_cli.training.finetune import FinetuneConfig


@dataclass
class MemberSummary:
    """One ensemble member: its parameter, losses, error and timings."""

    index: int
    parameter: str
    value: float
    error: float
    """Mean AD normal angle (degrees) on the whole selection set (inf if diverged)."""
    metrics: dict[str, Any]
    final_loss: float
    final_value_term: float
    final_gradient_term: float
    """Means over the last (up to) 10 steps."""
    targets_seconds: float
    train_seconds: float
    seconds: float
    """targets + training, evaluations excluded."""
    seconds_per_step: float
    curve: list[tuple[float, int, float]]
    """(seconds, step, mean angle on ``curve_points`` points); seconds since the member
    started, targets included, evaluations excluded; step 0 is M itself."""
    value_terms: list[float] = field(default_factory=list)
    gradient_terms: list[float] = field(default_factory=list)
    diverged: bool = False
    steps_done: int = 0
    compile: dict[str, Any] = field(default_factory=dict)
    """Whether the steps were compiled, why, and the compilation's seconds (automatic ``--compile``)."""

    def to_dict(self, history: bool = False) -> dict[str, Any]:
        data = asdict(self)
        data["curve"] = [list(c) for c in self.curve]
        if not history:
            data.pop("value_terms")
            data.pop("gradient_terms")
        return data


@dataclass
class FinetuneResult:
    """Outcome of :func:`finetune`."""

    field: torch.nn.Module
    """The best member (a new module; trainable copy of M's architecture)."""
    parameter: str
    """``sigma`` (polyfit targets) or ``h`` (FD targets)."""
    value: float
    """The best member's sigma or h."""
    best_index: int
    members: list[MemberSummary]
    criterion: str
    """``mesh`` or ``polyfit-agreement``."""
    pre_error: float
    """Mean AD normal angle of M under the same criterion (degrees)."""
    pre_metrics: dict[str, Any]
    seconds: float
    """Total wall time of :func:`finetune`."""
    setup_seconds: float
    """Pool + selection set + M's error."""
    config: FinetuneConfig
    target: str = "polyfit"

    @property
    def best(self) -> MemberSummary:
        return self.members[self.best_index]

    @property
    def error(self) -> float:
        """The best member's mean AD normal angle (degrees)."""
        return self.best.error

    @property
    def improved(self) -> bool:
        """Whether the best member beats M under the criterion (short runs may not:
        Adam's first steps at lr 2e-3 raise the error before it falls)."""
        return self.error < self.pre_error

    def to_dict(self, history: bool = False) -> dict[str, Any]:
        """Plain data (JSON / checkpoint safe); ``history`` adds the per-step losses."""
        return {
            "kind": "finetune",
            "target": self.target,
            "parameter": self.parameter,
            "value": self.value,
            "best_index": self.best_index,
            "criterion": self.criterion,
            "pre_error_deg": self.pre_error,
            "post_error_deg": self.error,
            "improved": self.improved,
            "pre_metrics": self.pre_metrics,
            "post_metrics": self.best.metrics,
            "seconds": self.seconds,
            "setup_seconds": self.setup_seconds,
            "members": [m.to_dict(history) for m in self.members],
            "config": asdict(self.config),
        }


def finetuned_checkpoint(result: FinetuneResult, parent: Checkpoint) -> Checkpoint:
    """A checkpoint of the best member, with ``parent``'s frame and a link to it."""
    return Checkpoint(field=result.field, center=list(parent.center), scale=parent.scale,
                      source=parent.source, training=result.to_dict(),
                      parent={"sha256": parent.sha256, "parent": parent.parent})


def plot_accuracy_vs_time(result: FinetuneResult, path: str | Path, *, force: bool = False) -> Path:
    """PNG of each member's AD normal error (degrees, on the first ``curve_points``
    selection points) against its wall time (seconds, targets included), with M's
    error as a dashed line; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hnf_cli.io.atomic import atomic_output

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for member in result.members:
        seconds, _, angle = zip(*member.curve)
        marker = "*" if member.index == result.best_index else "."
        ax.plot(seconds, angle, marker=marker, label=f"{member.parameter} = {member.value:.3g}")
    ax.axhline(result.pre_error, color="k", linestyle="--", label="pre-trained (AD)")
    ax.set_xlabel("wall time (s, targets included)")
    ax.set_ylabel(f"AD normal angle error (deg, {result.criterion})")
    ax.set_title(f"fine-tuning with {result.target} targets")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_output(path, force=force) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return Path(path)
