"""The paper's tables from per-shape ``hnf evaluate`` reports (the ``make table1`` / ``make table2`` step).

    python benchmarks/tables.py table1 OUT.md SHAPE.eval.json ... [--arch ngp] [--settings TEXT]
    python benchmarks/tables.py table2 OUT.md DIR SHAPE ... [--arch ngp] [--settings TEXT]

Table 1: one ``SHAPE.eval.json`` per shape (the shape is the file name up to its first dot);
also writes ``OUT-angles.png`` (per-shape angle errors with the paper's means).
Table 2: ``DIR/SHAPE.VARIANT.eval.json`` and ``.run.json`` for each shape; also writes
``OUT-curves.png`` (accuracy against fine-tuning time). Both end with the paper's rows beside
hnf's in the same columns (:mod:`hnf_cli.evaluation.paper_tables`) for grid ``--arch``, whose
settings ``--settings`` describes. Each file is written atomically
(:func:`hnf_cli.io.atomic.atomic_output`) and the table is printed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from hnf_cli.errors import HnfError
from hnf_cli.evaluation.paper_tables import plot_table1_angles, table1_side_by_side, table2_side_by_side
from hnf_cli.evaluation.tables import load_table2_reports, plot_table2_curves, table1_document, table2_document
from hnf_cli.io.atomic import atomic_output

USAGE = ("usage: python benchmarks/tables.py table1 OUT.md REPORT.json ... [--arch A] [--settings TEXT]\n"
         "       python benchmarks/tables.py table2 OUT.md DIR SHAPE ... [--arch A] [--settings TEXT]")


def _write(out: Path, text: str) -> None:
    with atomic_output(out, force=True) as tmp:
        tmp.write_text(text)


def table2_main(out: Path, directory: Path, shapes: list[str], arch: str = "ngp", settings: str = "") -> int:
    """Table 2 of the reports in ``directory`` to ``out`` (the paper's rows beside them) and its
    curves beside it."""
    evals, runs = load_table2_reports(directory, shapes)
    text = table2_document(evals, runs)
    if text is None:
        print(f"no evaluation reports in {directory}", file=sys.stderr)
        return 1
    first = next(r for v in evals.values() for r in v.values())
    described = settings or f"{first.get('eval_points')} evaluation points"
    _write(out, text + "\n" + table2_side_by_side({s: v for s, v in evals.items() if v}, arch, described))
    plot = plot_table2_curves(runs, evals, out.with_name(out.stem + "-curves.png"))
    print(out.read_text())
    if plot is not None:
        print(f"accuracy-vs-time plot: {plot}")
    return 0


def table1_main(out: Path, paths: list[Path], arch: str = "ngp", settings: str = "") -> int:
    """Table 1 of the reports ``paths`` to ``out`` (the paper's rows beside them) and the angle plot."""
    reports = [json.loads(p.read_text()) for p in paths]
    names = [p.name.split(".")[0] for p in paths]
    first = reports[0].get("settings", {})
    described = (settings + "; " if settings else "") + (f"{reports[0].get('eval_points')} evaluation points, "
                                                         f"sampler {first.get('sampler')}, k {first.get('k')}")
    _write(out, table1_document(reports, names) + "\n" + table1_side_by_side(reports, names, arch, described))
    plot = plot_table1_angles(reports, names, arch, out.with_name(out.stem + "-angles.png"))
    print(out.read_text())
    if plot is not None:
        print(f"angle plot: {plot}")
    return 0


def _options(argv: list[str]) -> tuple[list[str], dict[str, str]]:
    """Positional arguments and the ``--arch`` / ``--settings`` values."""
    rest, options = [], {"arch": "ngp", "settings": ""}
    words = iter(argv)
    for word in words:
        if word in ("--arch", "--settings"):
            options[word[2:]] = next(words, "")
        else:
            rest.append(word)
    return rest, options


def main(argv: list[str]) -> int:
    argv, options = _options(argv)
    if len(argv) >= 4 and argv[0] == "table2":
        return table2_main(Path(argv[1]), Path(argv[2]), argv[3:], **options)
    if len(argv) < 3 or argv[0] != "table1":
        print(USAGE, file=sys.stderr)
        return 2
    return table1_main(Path(argv[1]), [Path(p) for p in argv[2:]], **options)


if __name__ == "__main__":
    try:
        raise SystemExit(main(sys.argv[1:]))
    except (HnfError, OSError, json.JSONDecodeError) as exc:  # a missing folder or report: one line
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(1) from None
