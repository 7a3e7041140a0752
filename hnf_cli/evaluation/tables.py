"""Assemble per-shape ``hnf evaluate`` reports into the paper's tables (Markdown).

    python -m hnf_cli.evaluation.tables table1 OUT.md SHAPE.eval.json ...

Table 1 layout (the paper's appendix table): per shape L2, Ang, AA@1, AA@2 for AD, FD
and Ours (polynomial fit) with the chosen h and sigma, RRE for FD and Ours, then a mean
row; the summary below adds GAD, SFD and SFD_256 averaged over the shapes (Table 1).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

NORMAL_COLUMNS = ("l2", "ang_deg", "aa1", "aa2")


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
    labels = {"ad": "AD", "fd": "FD", "gad": "GAD", "sfd": "SFD", "sfd256": "SFD_256", "polyfit": "Ours (polyfit)"}
    for method in ("ad", "fd", "gad", "sfd", "sfd256", "polyfit"):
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


def main(argv: list[str]) -> int:
    if len(argv) < 3 or argv[0] != "table1":
        print("usage: python -m hnf_cli.evaluation.tables table1 OUT.md REPORT.json ...", file=sys.stderr)
        return 2
    out = Path(argv[1])
    paths = [Path(p) for p in argv[2:]]
    reports = [json.loads(p.read_text()) for p in paths]
    names = [p.name.split(".")[0] for p in paths]
    settings = reports[0].get("settings", {})
    header = (f"# Table 1: operator accuracy ({len(reports)} shapes, {reports[0].get('eval_points')} evaluation "
              f"points per shape, k = {settings.get('k')}, sampler {settings.get('sampler')})\n\n"
              "Normals: L2, mean angle (deg), AA@1/AA@2 (%) against area-weighted vertex normals; curvature: "
              "mean RRE of the mean curvature in the normalised frame against the cotangent ground truth. "
              "h and sigma chosen per shape by `hnf sweep-sigma`.\n\n")
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(header + table1_markdown(reports, names))
    tmp.replace(out)
    print(out.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
