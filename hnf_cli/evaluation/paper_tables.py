"""The paper's Tables 1 and 2 beside hnf's, in the same columns (``make table1`` / ``make table2``).

The paper's figures are copied from its text (``../shared/paper``: Table 1 "Operator
evaluation", Table 2 "Effect of fine-tuning", the appendix's per-shape Instant NGP table);
they average 15 FamousShape meshes, of which the bunny and the hand are among hnf's shared
meshes. hnf's rows average its own per-shape ``hnf evaluate`` reports.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from hnf_cli.io.atomic import atomic_output

__all__ = ["PAPER_TABLE1", "PAPER_TABLE1_SHAPES", "PAPER_TABLE2", "plot_table1_angles", "table1_side_by_side",
           "table2_side_by_side"]

T1_COLUMNS = ("l2", "ang_deg", "aa1", "aa2", "rre")
T2_COLUMNS = ("l2", "ang_deg", "aa1", "aa2", "cd", "fscore")
NONE = float("nan")

PAPER_TABLE1: dict[str, dict[str, tuple[float, ...]]] = {
    "ngp": {"ad": (0.21, 12.40, 1.58, 6.12, NONE), "fd": (0.07, 4.20, 26.86, 55.22, 3.67),
            "gad": (0.05, 2.99, 38.35, 66.86, NONE), "sfd": (0.95, 57.67, 0.01, 0.07, NONE),
            "sfd256": (0.11, 6.30, 4.90, 17.15, NONE), "polyfit": (0.05, 2.80, 42.92, 67.90, 0.89)},
    "dense": {"ad": (0.11, 6.55, 11.49, 29.40, NONE), "fd": (0.07, 3.97, 30.66, 55.06, 2.62),
              "gad": (0.05, 3.24, 40.50, 64.01, NONE), "sfd": (0.94, 57.62, 0.01, 0.07, NONE),
              "sfd256": (0.10, 6.12, 5.09, 17.64, NONE), "polyfit": (0.06, 3.31, 38.95, 62.65, 0.89)},
    "triplane": {"ad": (0.15, 8.59, 3.61, 13.13, NONE), "fd": (0.07, 4.19, 23.42, 51.27, 4.12),
                 "gad": (0.05, 2.92, 34.75, 64.23, NONE), "sfd": (0.94, 57.65, 0.01, 0.07, NONE),
                 "sfd256": (0.10, 6.23, 4.88, 17.19, NONE), "polyfit": (0.06, 3.23, 35.67, 62.74, 0.90)},
}
"""Table 1 of the paper: mean L2, Ang (deg), AA@1, AA@2 (%), mean-curvature RRE per grid and operator."""

PAPER_TABLE1_SHAPES: dict[str, dict[str, tuple[float, ...]]] = {
    "bunny": {"ad": (0.12, 6.95, 2.13, 8.19, NONE), "fd": (0.03, 1.79, 42.46, 78.31, 1.37),
              "polyfit": (0.02, 1.26, 67.98, 88.39, 0.72)},
    "hand": {"ad": (0.14, 8.03, 1.40, 5.54, NONE), "fd": (0.04, 2.12, 19.60, 55.55, 1.27),
             "polyfit": (0.02, 1.44, 39.32, 79.82, 0.86)},
}
"""The appendix's Instant NGP rows of the two shapes hnf's meshes share with the paper's."""

PAPER_TABLE2: dict[str, dict[str, tuple[float, ...]]] = {
    "ngp": {"pre": (0.21, 12.40, 1.58, 6.12, 9.24e-4, 93.07), "eikonal": (0.11, 6.51, 12.24, 31.48, 9.23e-4, 92.90),
            "fd-eikonal": (0.20, 12.46, 0.48, 6.04, 9.20e-4, 93.09),
            "ft-fd": (0.08, 5.14, 21.16, 46.63, 9.35e-4, 90.24),
            "ft-polyfit": (0.05, 3.19, 33.60, 60.24, 9.28e-4, 92.28)},
    "dense": {"pre": (0.11, 6.56, 11.42, 29.37, 9.26e-4, 89.83),
              "eikonal": (0.16, 9.82, 12.70, 27.42, 9.24e-4, 87.79),
              "fd-eikonal": (0.10, 6.17, 13.71, 33.27, 9.25e-4, 89.85),
              "ft-fd": (0.09, 5.09, 18.82, 41.52, 9.23e-4, 88.94),
              "ft-polyfit": (0.08, 4.40, 29.32, 51.40, 9.25e-4, 87.66)},
}
"""Table 2 of the paper: autodiff normals (L2, Ang, AA@1, AA@2) and mesh (CD, F-score %) per model."""

GRID_NAMES = {"ngp": "Instant NGP", "dense": "Dense Grid", "triplane": "Tri-plane"}
T1_LABELS = {"ad": "AD", "fd": "FD", "gad": "GAD", "sfd": "SFD", "sfd256": "SFD_256", "polyfit": "Ours (polyfit)"}
T2_LABELS = {"pre": "- (pre-trained)", "eikonal": "Eikonal*", "fd-eikonal": "FD-Eikonal*", "ft-fd": "FD",
             "ft-polyfit": "Ours (polyfit)"}


def _cell(value: float, column: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if column == "cd":
        return f"{value:.2e}"
    return f"{value:.2f}" if column != "l2" else f"{value:.3f}"


def _mean(values: list[float]) -> float:
    finite = [v for v in values if v is not None and not math.isnan(v)]
    return sum(finite) / len(finite) if finite else NONE


def _t1_row(report: dict[str, Any], method: str) -> tuple[float, ...]:
    normals = next((r for r in report["rows"] if r["target"] == "normals" and r["method"] == method), None)
    curvature = next((r for r in report["rows"] if r["target"] == "curvature" and r["method"] == method), None)
    values = [normals[c] if normals else NONE for c in T1_COLUMNS[:4]]
    return (*values, curvature["rre_mean"] if curvature else NONE)


def table1_side_by_side(reports: list[dict[str, Any]], names: list[str], arch: str, settings: str) -> str:
    """The paper's Table 1 row of ``arch`` and hnf's mean over ``reports``, operator by operator,
    then the shapes both hold (bunny, hand) from the paper's appendix beside hnf's."""
    paper = PAPER_TABLE1.get(arch, {})
    lines = [f"## Beside the paper: Table 1, {GRID_NAMES.get(arch, arch)}", "",
             f"Paper: mean of 15 FamousShape meshes (its settings). hnf: mean of {len(reports)} shared meshes "
             f"({', '.join(names)}); {settings}.", "",
             "| operator | source | L2 | Ang (deg) | AA@1 (%) | AA@2 (%) | RRE |", "|---|---|---|---|---|---|---|"]
    for method, label in T1_LABELS.items():
        ours = [_t1_row(r, method) for r in reports]
        if method not in paper and not any(not math.isnan(v) for row in ours for v in row):
            continue
        if method in paper:
            lines.append(f"| {label} | paper | " + " | ".join(_cell(v, c) for v, c in zip(paper[method],
                                                                                          T1_COLUMNS)) + " |")
        mean = [_mean([row[i] for row in ours]) for i in range(len(T1_COLUMNS))]
        lines.append(f"| {label} | hnf | " + " | ".join(_cell(v, c) for v, c in zip(mean, T1_COLUMNS)) + " |")
    shared = [n for n in names if n in PAPER_TABLE1_SHAPES]
    if arch == "ngp" and shared:
        lines += ["", "The shapes in both (the paper's appendix table of Instant NGP, with its per-shape sigma and "
                  "h):", "", "| shape | operator | source | L2 | Ang (deg) | AA@1 (%) | AA@2 (%) | RRE |",
                  "|---|---|---|---|---|---|---|---|"]
        for name in shared:
            report = reports[names.index(name)]
            for method in ("ad", "fd", "polyfit"):
                for source, row in (("paper", PAPER_TABLE1_SHAPES[name][method]), ("hnf", _t1_row(report, method))):
                    lines.append(f"| {name} | {T1_LABELS[method]} | {source} | " +
                                 " | ".join(_cell(v, c) for v, c in zip(row, T1_COLUMNS)) + " |")
    return "\n".join(lines) + "\n"


def _t2_row(report: dict[str, Any]) -> tuple[float, ...]:
    ad = next((r for r in report["rows"] if r["target"] == "normals" and r["method"] == "ad"), {})
    surface = report.get("surface") or {}
    fscore = surface.get("fscore")
    return (ad.get("l2", NONE), ad.get("ang_deg", NONE), ad.get("aa1", NONE), ad.get("aa2", NONE),
            surface.get("chamfer", NONE), NONE if fscore is None else 100 * fscore)


def table2_side_by_side(evals: dict[str, dict[str, dict[str, Any]]], arch: str, settings: str) -> str:
    """The paper's Table 2 rows of ``arch`` and hnf's means over the shapes, model by model."""
    paper = PAPER_TABLE2.get(arch, {})
    shapes = sorted(evals)
    lines = [f"## Beside the paper: Table 2, {GRID_NAMES.get(arch, arch)}", "",
             f"Paper: mean of 15 FamousShape meshes (its ensembles, 4000 steps). hnf: mean of the shapes evaluated "
             f"({', '.join(shapes)}); {settings}. CD: the paper's units; hnf's in its normalised frame [-1, 1]^3.",
             "", "| model | source | L2 | Ang (deg) | AA@1 (%) | AA@2 (%) | CD | F-score (%) |",
             "|---|---|---|---|---|---|---|---|"]
    for variant, label in T2_LABELS.items():
        ours = [_t2_row(v[variant]) for v in evals.values() if variant in v]
        if variant in paper:
            lines.append(f"| {label} | paper | " + " | ".join(_cell(v, c) for v, c in zip(paper[variant],
                                                                                          T2_COLUMNS)) + " |")
        if ours:
            mean = [_mean([row[i] for row in ours]) for i in range(len(T2_COLUMNS))]
            lines.append(f"| {label} | hnf ({len(ours)} shapes) | " +
                         " | ".join(_cell(v, c) for v, c in zip(mean, T2_COLUMNS)) + " |")
    return "\n".join(lines) + "\n"


def plot_table1_angles(reports: list[dict[str, Any]], names: list[str], arch: str, path: Path) -> Path | None:
    """Per-shape mean angle errors of AD, FD and polyfit (bars), the paper's means (dashed lines)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    methods = (("ad", "tab:red"), ("fd", "tab:orange"), ("polyfit", "tab:blue"))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.0 * len(names) + 2), 4.4), dpi=120)
    width = 0.27
    for i, (method, colour) in enumerate(methods):
        values = [_t1_row(r, method)[1] for r in reports]
        ax.bar([x + (i - 1) * width for x in range(len(names))], values, width, color=colour,
               label=f"{T1_LABELS[method]} (hnf)")
        paper = PAPER_TABLE1.get(arch, {}).get(method)
        if paper is not None:
            ax.axhline(paper[1], color=colour, ls="--", lw=1.0, label=f"{T1_LABELS[method]}: the paper's mean")
    ax.set_xticks(range(len(names)), names, rotation=20)
    ax.set_ylabel("mean angle error (deg)")
    ax.set_title(f"Table 1, {GRID_NAMES.get(arch, arch)}: hnf per shape (bars), the paper's means over 15 shapes "
                 "(dashed)", fontsize=9)
    ax.set_yscale("log")
    ax.grid(axis="y", which="both", alpha=0.3)
    # below the axes: inside, it covered the tallest bars
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.2), frameon=False)
    fig.tight_layout()
    with atomic_output(path, force=True) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
