"""The paper's tables from per-shape ``hnf evaluate`` reports (the ``make table1`` / ``make table2`` step).

    python benchmarks/tables.py table1 OUT.md SHAPE.eval.json ...
    python benchmarks/tables.py table2 OUT.md DIR SHAPE ...

Table 1: one ``SHAPE.eval.json`` per shape (the shape is the file name up to its first dot).
Table 2: ``DIR/SHAPE.VARIANT.eval.json`` and ``.run.json`` for each shape; also writes
``OUT-curves.png`` (accuracy against fine-tuning time). Each file is written atomically
(:func:`hnf_cli.io.atomic.atomic_output`) and the table is printed.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from hnf_cli.evaluation.tables import load_table2_reports, plot_table2_curves, table1_document, table2_document
from hnf_cli.io.atomic import atomic_output

USAGE = ("usage: python benchmarks/tables.py table1 OUT.md REPORT.json ...\n"
         "       python benchmarks/tables.py table2 OUT.md DIR SHAPE ...")


def _write(out: Path, text: str) -> None:
    with atomic_output(out, force=True) as tmp:
        tmp.write_text(text)


def table2_main(out: Path, directory: Path, shapes: list[str]) -> int:
    """Table 2 of the reports in ``directory`` to ``out`` and its curves beside it."""
    evals, runs = load_table2_reports(directory, shapes)
    text = table2_document(evals, runs)
    if text is None:
        print(f"no evaluation reports in {directory}", file=sys.stderr)
        return 1
    _write(out, text)
    plot = plot_table2_curves(runs, evals, out.with_name(out.stem + "-curves.png"))
    print(out.read_text())
    if plot is not None:
        print(f"accuracy-vs-time plot: {plot}")
    return 0


def table1_main(out: Path, paths: list[Path]) -> int:
    """Table 1 of the reports ``paths`` to ``out``."""
    reports = [json.loads(p.read_text()) for p in paths]
    _write(out, table1_document(reports, [p.name.split(".")[0] for p in paths]))
    print(out.read_text())
    return 0


def main(argv: list[str]) -> int:
    if len(argv) >= 4 and argv[0] == "table2":
        return table2_main(Path(argv[1]), Path(argv[2]), argv[3:])
    if len(argv) < 3 or argv[0] != "table1":
        print(USAGE, file=sys.stderr)
        return 2
    return table1_main(Path(argv[1]), [Path(p) for p in argv[2:]])


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
