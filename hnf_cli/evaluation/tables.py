"""Assemble per-shape ``hnf evaluate`` reports into the paper's tables (Markdown).

The command line that writes them (``make table1``, ``make table2``) is
``benchmarks/tables.py``:

    python benchmarks/tables.py table1 OUT.md SHAPE.eval.json ...
    python benchmarks/tables.py table2 OUT.md DIR SHAPE ...

Table 1 layout (the paper's appendix table): per shape L2, Ang, AA@1, AA@2 for AD, FD
and Ours (polynomial fit) with the chosen h and sigma, RRE for FD and Ours, then a mean
row; the summary below adds GAD, SFD and SFD_256 averaged over the shapes (Table 1).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hnf_cli.io.atomic import atomic_output
from hnf_cli.methods import METHODS, NORMAL_METHODS

NORMAL_COLUMNS = ("l2", "ang_deg", "aa1", "aa2")
TABLE_LABELS = {"sfd256": "SFD_256", "polyfit": "Ours (polyfit)"}
"""The paper's names where they differ from the methods' labels."""


def _rows(report: dict[str, Any]) -> tuple[dict[str, dict], dict[str, dict]]:
    normals = {r["method"]: r for r in report["rows"] if r["target"] == "normals"}
    curvature = {r["method"]: r for r in report["rows"] if r["target"] == "curvature"}
    return normals, curvature


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else float("nan")


def table1_markdown(reports: list[dict[str, Any]], names: list[str]) -> str:
    """The Table 1 Markdown for ``reports`` (one ``hnf evaluate`` JSON per shape)."""
    head = ("| shape | AD L2 | AD Ang | AD AA@1 | AD AA@2 | FD h | FD L2 | FD Ang | FD AA@1 | FD AA@2 "
            "| Ours sigma | Ours L2 | Ours Ang | Ours AA@1 | Ours AA@2 | FD RRE (h) | Ours RRE (sigma) |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    sums: dict[str, list[float]] = {}
    for name, report in zip(names, reports):
        normals, curvature = _rows(report)
        cells = [name]
        for method in ("ad", "fd", "polyfit"):
            row = normals.get(method)
            if method != "ad":
                cells.append(f"{row['value']:.3g}" if row else "-")
            for col in NORMAL_COLUMNS:
                value = row[col] if row else float("nan")
                sums.setdefault(f"{method}.{col}", []).append(value)
                cells.append(f"{value:.4f}" if col == "l2" else f"{value:.2f}")
        for method in ("fd", "polyfit"):
            row = curvature.get(method)
            value = row["rre_mean"] if row else float("nan")
            sums.setdefault(f"{method}.rre", []).append(value)
            cells.append(f"{value:.3f} ({row['value']:.3g})" if row else "-")
        lines.append("| " + " | ".join(cells) + " |")
    mean = ["**mean**"]
    for method in ("ad", "fd", "polyfit"):
        if method != "ad":
            mean.append("")
        for col in NORMAL_COLUMNS:
            value = _mean(sums[f"{method}.{col}"])
            mean.append(f"**{value:.4f}**" if col == "l2" else f"**{value:.2f}**")
    for method in ("fd", "polyfit"):
        mean.append(f"**{_mean(sums[f'{method}.rre']):.3f}**")
    lines.append("| " + " | ".join(mean) + " |")

    summary = ["", "Summary over the shapes (mean of the per-shape figures; RRE is the mean per-point RRE):", "",
               "| operator | L2 | Ang (deg) | AA@1 (%) | AA@2 (%) | RRE |", "|---|---|---|---|---|---|"]
    labels = {**{m: METHODS[m].label for m in NORMAL_METHODS}, **TABLE_LABELS}
    for method in NORMAL_METHODS:
        per_shape = [_rows(r)[0].get(method) for r in reports]
        if not any(per_shape):
            continue
        vals = [_mean([row[c] for row in per_shape if row]) for c in NORMAL_COLUMNS]
        curv = [_rows(r)[1].get(method) for r in reports]
        rre = _mean([c["rre_mean"] for c in curv if c]) if any(curv) else None
        summary.append(f"| {labels[method]} | {vals[0]:.4f} | {vals[1]:.2f} | {vals[2]:.2f} | {vals[3]:.2f} | "
                       f"{'-' if rre is None else f'{rre:.3f}'} |")
    wins = _win_counts(reports, names)
    summary += ["", wins]
    return "\n".join(lines + summary) + "\n"


def _win_counts(reports: list[dict[str, Any]], names: list[str]) -> str:
    """The paper's qualitative claims, counted shape by shape."""
    poly_fd = fd_ad = rre = 0
    exceptions = []
    for name, report in zip(names, reports):
        normals, curvature = _rows(report)
        try:
            a, f, p = normals["ad"]["ang_deg"], normals["fd"]["ang_deg"], normals["polyfit"]["ang_deg"]
            poly_fd += p < f
            fd_ad += f < a
            if not (p < f < a):
                exceptions.append(f"{name} (Ang: AD {a:.2f}, FD {f:.2f}, Ours {p:.2f})")
        except KeyError:
            pass
        try:
            ok = curvature["polyfit"]["rre_mean"] < curvature["fd"]["rre_mean"]
            rre += ok
            if not ok:
                exceptions.append(f"{name} (RRE: FD {curvature['fd']['rre_mean']:.3f}, "
                                  f"Ours {curvature['polyfit']['rre_mean']:.3f})")
        except KeyError:
            pass
    n = len(reports)
    text = (f"Ours < FD on angle error: {poly_fd}/{n} shapes; FD < AD: {fd_ad}/{n}; "
            f"Ours < FD on RRE: {rre}/{n}.")
    if exceptions:
        text += " Exceptions: " + "; ".join(exceptions) + "."
    return text


TABLE2_VARIANTS: tuple[tuple[str, str], ...] = (
    ("pre", "pre-trained (-)"),
    ("eikonal", "Eikonal*"),
    ("fd-eikonal", "FD-Eikonal*"),
    ("ft-fd", "FD fine-tuning"),
    ("ft-polyfit", "Ours (polyfit fine-tuning)"),
)
"""Table 2's rows: file stem of each variant and its label (* = trained from scratch
with the regulariser)."""


TABLE2_TARGETS: dict[str, float] = {"angle_ratio": 0.3, "chamfer": 0.02, "fscore_points": 1.0, "seconds": 300.0}
"""Issue 20's targets for polynomial-fit fine-tuning against the pre-trained field."""


def _run_seconds(run: dict[str, Any] | None) -> float:
    """Wall time of the job that made a variant (train or finetune report)."""
    if not run:
        return float("nan")
    for key in ("total_seconds", "seconds"):
        if isinstance(run.get(key), (int, float)):
            return float(run[key])
    return float("nan")


def _run_choice(run: dict[str, Any] | None) -> str:
    if not run or "chosen" not in run:
        return ""
    return ", ".join(f"{k} {v:.3g}" for k, v in run["chosen"].items())


def table2_markdown(shapes: dict[str, dict[str, dict[str, Any]]],
                    runs: dict[str, dict[str, dict[str, Any] | None]]) -> str:
    """Table 2 (effect of fine-tuning) as Markdown.

    Parameters
    ----------
    shapes
        ``{shape: {variant: hnf evaluate report}}`` with variants from :data:`TABLE2_VARIANTS`.
    runs
        ``{shape: {variant: hnf train / hnf finetune --json report or None}}`` (wall times,
        chosen sigma or h).
    """
    head = "| shape | model | L2 | Ang (deg) | AA@1 (%) | AA@2 (%) | CD | F-score (%) | wall time (s) | chosen |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    sums: dict[str, dict[str, list[float]]] = {}
    checks = []
    for shape, variants in shapes.items():
        for variant, label in TABLE2_VARIANTS:
            report = variants.get(variant)
            if report is None:
                continue
            ad = _rows(report)[0].get("ad", {})
            surface = report.get("surface") or {}
            row = {"l2": ad.get("l2", float("nan")), "ang_deg": ad.get("ang_deg", float("nan")),
                   "aa1": ad.get("aa1", float("nan")), "aa2": ad.get("aa2", float("nan")),
                   "cd": surface.get("chamfer", float("nan")), "fscore": 100 * surface.get("fscore", float("nan")),
                   "seconds": _run_seconds(runs.get(shape, {}).get(variant))}
            for key, value in row.items():
                sums.setdefault(variant, {}).setdefault(key, []).append(value)
            lines.append(f"| {shape} | {label} | {row['l2']:.4f} | {row['ang_deg']:.2f} | {row['aa1']:.2f} | "
                         f"{row['aa2']:.2f} | {row['cd']:.3e} | {row['fscore']:.2f} | {row['seconds']:.0f} | "
                         f"{_run_choice(runs.get(shape, {}).get(variant))} |")
        pre, ours, fd = variants.get("pre"), variants.get("ft-polyfit"), variants.get("ft-fd")
        if pre and ours:
            a0, a1 = _rows(pre)[0]["ad"]["ang_deg"], _rows(ours)[0]["ad"]["ang_deg"]
            c0, c1 = pre["surface"]["chamfer"], ours["surface"]["chamfer"]
            f0, f1 = pre["surface"]["fscore"], ours["surface"]["fscore"]
            a_fd = _rows(fd)[0]["ad"]["ang_deg"] if fd else None
            checks.append((shape, a1 / a0, c1 / c0 - 1, 100 * (f1 - f0), a1, a_fd,
                           _run_seconds(runs.get(shape, {}).get("ft-polyfit"))))
    for variant, label in TABLE2_VARIANTS:
        if variant not in sums:
            continue
        m = {k: _mean(v) for k, v in sums[variant].items()}
        lines.append(f"| **mean** | {label} | {m['l2']:.4f} | {m['ang_deg']:.2f} | {m['aa1']:.2f} | "
                     f"{m['aa2']:.2f} | {m['cd']:.3e} | {m['fscore']:.2f} | {m['seconds']:.0f} | |")
    out = lines + [""]
    if checks:
        out.append(f"Polynomial-fit fine-tuning against the pre-trained field (targets: AD angle ratio <= "
                   f"{TABLE2_TARGETS['angle_ratio']}, Chamfer change <= +{100 * TABLE2_TARGETS['chamfer']:.0f} %, "
                   f"F-score within {TABLE2_TARGETS['fscore_points']:.0f} point, polyfit targets better than FD "
                   f"targets, fine-tuning <= {TABLE2_TARGETS['seconds']:.0f} s):")
        out.append("")
        met_all = 0
        for shape, ratio, cd, df, a_poly, a_fd, seconds in checks:
            misses = [name for name, bad in (
                ("angle", not ratio <= TABLE2_TARGETS["angle_ratio"]),
                ("Chamfer", not cd <= TABLE2_TARGETS["chamfer"]),
                ("F-score", not abs(df) <= TABLE2_TARGETS["fscore_points"]),
                ("polyfit < FD", a_fd is not None and not a_poly < a_fd),
                ("time", seconds > TABLE2_TARGETS["seconds"])) if bad]
            met_all += not misses
            vs_fd = "" if a_fd is None else f", FD targets {a_fd:.2f} deg"
            out.append(f"- {shape}: angle ratio {ratio:.2f}, Chamfer {100 * cd:+.1f} %, F-score {df:+.2f} points"
                       f"{vs_fd}, {seconds:.0f} s -> " + ("met" if not misses else "MISSED: " + ", ".join(misses)))
        out.append("")
        out.append(f"All targets met on {met_all} of {len(checks)} shapes.")
    return "\n".join(out) + "\n"


def plot_table2_curves(runs: dict[str, dict[str, dict[str, Any] | None]],
                       shapes: dict[str, dict[str, dict[str, Any]]], path: Path) -> Path | None:
    """Accuracy (AD normal angle on the selection points) against fine-tuning wall time,
    one panel per shape, one line per fine-tuning member; dashed lines: the pre-trained
    field and the eikonal baselines (their angle from ``hnf evaluate``). None without
    matplotlib or curves."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    names = [s for s in runs if any((runs[s].get(v) or {}).get("members") for v in ("ft-fd", "ft-polyfit"))]
    if not names:
        return None
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), squeeze=False)
    for ax, shape in zip(axes[0], names):
        for variant, colour in (("ft-fd", "tab:orange"), ("ft-polyfit", "tab:blue")):
            for member in (runs[shape].get(variant) or {}).get("members", []):
                curve = member.get("curve") or []
                if curve:
                    t, _, a = zip(*curve)
                    param = next(k for k in member if k in ("sigma", "h"))
                    ax.plot(t, a, marker=".", color=colour,
                            label=f"{'FD' if variant == 'ft-fd' else 'polyfit'} {param} {member[param]:.3g}")
        for variant, style in (("pre", "k--"), ("eikonal", "g:"), ("fd-eikonal", "m:")):
            report = shapes.get(shape, {}).get(variant)
            if report:
                ax.axhline(_rows(report)[0]["ad"]["ang_deg"], linestyle=style[1:], color=style[0],
                           label=dict(TABLE2_VARIANTS)[variant])
        ax.set_title(shape)
        ax.set_xlabel("fine-tuning wall time (s, targets included)")
        ax.set_ylabel("AD normal angle error (deg)")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_output(path, force=True) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def _load_json(path: Path) -> dict[str, Any] | None:
    """A report, or None when it is absent or not (yet) valid JSON (a job still running)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def load_table2_reports(directory: Path, shapes: list[str]) -> tuple[dict[str, dict[str, dict[str, Any]]],
                                                                     dict[str, dict[str, dict[str, Any] | None]]]:
    """Per shape and variant, the ``hnf evaluate`` report (present ones only) and the job's run report."""
    evals = {s: {v: r for v, _ in TABLE2_VARIANTS if (r := _load_json(directory / f"{s}.{v}.eval.json"))}
             for s in shapes}
    runs = {s: {v: _load_json(directory / f"{s}.{v}.run.json") for v, _ in TABLE2_VARIANTS} for s in shapes}
    return evals, runs


def table2_document(evals: dict[str, dict[str, dict[str, Any]]],
                    runs: dict[str, dict[str, dict[str, Any] | None]]) -> str | None:
    """Table 2 with its title and legend; None without any evaluation report."""
    first = next((r for v in evals.values() for r in v.values()), None)
    if first is None:
        return None
    header = (f"# Table 2: effect of fine-tuning ({len(evals)} shapes, {first.get('eval_points')} evaluation "
              "points per shape)\n\n"
              "Autodiff surface normals of each model (L2, mean angle, AA@1/AA@2 against area-weighted vertex "
              "normals) and its marching-cubes surface (Chamfer distance in the normalised frame, F-score). "
              "* = trained from scratch with the regulariser; fine-tuning starts from the pre-trained field. "
              "Wall time of the job that made the model on this machine.\n\n")
    return header + table2_markdown(evals, runs)


def table1_document(reports: list[dict[str, Any]], names: list[str]) -> str:
    """Table 1 with its title and legend, for one ``hnf evaluate`` report per shape."""
    settings = reports[0].get("settings", {})
    header = (f"# Table 1: operator accuracy ({len(reports)} shapes, {reports[0].get('eval_points')} evaluation "
              f"points per shape, k = {settings.get('k')}, sampler {settings.get('sampler')})\n\n"
              "Normals: L2, mean angle (deg), AA@1/AA@2 (%) against area-weighted vertex normals; curvature: "
              "mean RRE of the mean curvature in the normalised frame against the cotangent ground truth. "
              "h and sigma chosen per shape by `hnf sweep-sigma`.\n\n")
    return header + table1_markdown(reports, names)
