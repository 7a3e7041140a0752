"""The paper's telescopic search for an operator's length parameter (sigma or h).

Level 1 evaluates a coarse grid (sigma in {10^i : -5 <= i <= 1}; FD's h in
{2/2^i : 5 <= i <= 9}); level 2 evaluates ``fine`` values uniformly spaced between the
best coarse value and its better neighbour; the best value overall wins (appendix A.3).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from hnf_cli.errors import HnfUsageError

SIGMA_GRID = tuple(10.0**i for i in range(-5, 2))
H_GRID = tuple(2.0 / 2**i for i in range(5, 10))


@dataclass
class SweepResult:
    """Every evaluated (value, score), in evaluation order, and the best value."""

    best: float
    best_score: float
    curve: list[tuple[float, float]] = field(default_factory=list)
    coarse: list[float] = field(default_factory=list)
    bracket: tuple[float, float] | None = None


def telescopic_search(objective: Callable[[float], float], coarse: tuple[float, ...] | list[float],
                      fine: int = 20, progress: Callable[[int, int], object] | None = None) -> SweepResult:
    """Minimise ``objective`` over positive values by a two-level sweep.

    Non-finite scores count as worst. ``fine`` = 0 stops after the coarse level.
    ``progress(done, total)`` is called after each evaluation.
    """
    coarse = sorted(float(v) for v in coarse)
    if len(coarse) < 2 or coarse[0] <= 0:
        raise HnfUsageError("a sweep needs at least two positive values")
    if fine < 0:
        raise HnfUsageError(f"fine must be >= 0, got {fine}")
    total = len(coarse) + fine
    curve: list[tuple[float, float]] = []

    def score(value: float) -> float:
        result = float(objective(value))
        result = result if math.isfinite(result) else math.inf
        curve.append((value, result))
        if progress is not None:
            progress(len(curve), total)
        return result

    scores = [score(v) for v in coarse]
    i = min(range(len(coarse)), key=lambda j: scores[j])
    bracket = None
    if fine > 0:
        neighbours = [j for j in (i - 1, i + 1) if 0 <= j < len(coarse)]
        j = min(neighbours, key=lambda n: scores[n])
        lo, hi = sorted((coarse[i], coarse[j]))
        bracket = (lo, hi)
        done = {v for v, _ in curve}
        for t in range(fine):
            value = lo + (hi - lo) * t / (fine - 1) if fine > 1 else (lo + hi) / 2
            if value not in done:
                score(value)
    best, best_score = min(curve, key=lambda vs: vs[1])
    return SweepResult(best=best, best_score=best_score, curve=curve, coarse=coarse, bracket=bracket)


def plot_sweep(result: SweepResult | None, path: str, *, xlabel: str, ylabel: str, title: str = "",
               criterion: Any = None) -> None:
    """Save the sweep curve (log x) with the chosen value marked, as a PNG; ``criterion`` (a
    :class:`~hnf_cli.operators.bandwidth.SigmaChoice`) adds the ground-truth-free criterion of
    ``--sigma auto`` on a second axis with its choice. ``result`` None: the criterion alone."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    handles = []
    if result is not None:
        pts = sorted((v, s) for v, s in result.curve if math.isfinite(s))
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", ms=3, lw=1, label="ground truth")
        ax.axvline(result.best, color="tab:red", ls="--", lw=1)
        ax.plot([result.best], [result.best_score], "r*", ms=12, label=f"best {result.best:.4g}")
        ax.set_ylabel(ylabel)
        ax.set_yscale("log")
        handles = ax.get_legend_handles_labels()
    if criterion is not None:
        cax = ax.twinx() if result is not None else ax
        cax.plot(criterion.midpoints, criterion.criterion, "s-", ms=3, lw=1, color="tab:green",
                 label="criterion (no ground truth)")
        cax.axvline(criterion.sigma, color="tab:green", ls=":", lw=1.5, label=f"auto {criterion.sigma:.4g}")
        cax.set_yscale("log")
        cax.set_ylabel("criterion: " + ("angle between neighbouring sigma (deg)" if criterion.target == "normals"
                                        else "|H change| between neighbouring sigma"))
        if cax is not ax:
            h2 = cax.get_legend_handles_labels()
            handles = (handles[0] + h2[0], handles[1] + h2[1])
        else:
            handles = cax.get_legend_handles_labels()
    ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_title(title)
    if handles:
        ax.legend(*handles, fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
