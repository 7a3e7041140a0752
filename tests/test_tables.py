"""Table assembly from evaluate reports (hnf_cli.evaluation.tables and the benchmarks/tables.py script)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from hnf_cli.evaluation.tables import table1_markdown

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "tables.py"


def main(argv: list[str]) -> int:
    """``python benchmarks/tables.py ARGV``, in this process."""
    spec = importlib.util.spec_from_file_location("bench_tables", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.main(argv)


def _report(ad, fd, poly, rre_fd, rre_poly):
    def normal(method, ang, value):
        return {"target": "normals", "method": method, "parameter": "h", "value": value, "l2": ang / 60,
                "ang_deg": ang, "aa1": 100 - ang, "aa2": 100 - ang / 2, "seconds": 1.0}

    rows = [normal("ad", ad, None), normal("fd", fd, 2 / 128), normal("gad", 2.0, 5e-3), normal("sfd", 57.0, 0.01),
            normal("sfd256", 3.5, 0.01), normal("polyfit", poly, 1e-2),
            {"target": "curvature", "method": "fd", "value": 2 / 64, "rre_mean": rre_fd, "seconds": 1.0},
            {"target": "curvature", "method": "polyfit", "value": 7e-3, "rre_mean": rre_poly, "seconds": 1.0}]
    return {"rows": rows, "eval_points": 100, "settings": {"k": 256, "sampler": "iid"}}


def test_table1_means_and_claims(tmp_path):
    reports = [_report(7.0, 1.2, 0.8, 0.4, 0.3), _report(5.0, 2.0, 2.5, 0.5, 0.6)]
    text = table1_markdown(reports, ["bunny", "cow"])
    lines = text.splitlines()
    assert lines[2].startswith("| bunny | 0.1167 | 7.00 |")
    mean = next(line for line in lines if line.startswith("| **mean**"))
    assert "**6.00**" in mean and "**1.60**" in mean and "**1.65**" in mean
    assert "| GAD |" in text and "| SFD_256 |" in text
    assert "Ours < FD on angle error: 1/2 shapes; FD < AD: 2/2; Ours < FD on RRE: 1/2." in text
    assert "cow (Ang: AD 5.00, FD 2.00, Ours 2.50)" in text
    paths = []
    for name, rep in zip(("bunny", "cow"), reports):
        path = tmp_path / f"{name}.eval.json"
        path.write_text(json.dumps(rep))
        paths.append(str(path))
    assert main(["table1", str(tmp_path / "t.md"), *paths]) == 0
    assert (tmp_path / "t.md").read_text().startswith("# Table 1")


def test_table2_without_reports_writes_nothing(tmp_path, capsys):
    out = tmp_path / "t2.md"
    assert main(["table2", str(out), str(tmp_path), "bunny", "cow"]) == 1
    assert "no evaluation reports" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def _ad_report(ang, chamfer, fscore):
    row = {"target": "normals", "method": "ad", "parameter": None, "value": None, "l2": ang / 60, "ang_deg": ang,
           "aa1": 50.0, "aa2": 70.0, "seconds": 1.0}
    return {"rows": [row], "eval_points": 100, "surface": {"chamfer": chamfer, "fscore": fscore}}


def test_table2_checks_each_target():
    """Issue 20's targets per shape: angle ratio, Chamfer change, F-score change, polyfit < FD, time."""
    from hnf_cli.evaluation.tables import table2_markdown

    shapes = {
        "bunny": {"pre": _ad_report(6.0, 1.00e-2, 0.700), "ft-fd": _ad_report(2.0, 1.01e-2, 0.699),
                  "ft-polyfit": _ad_report(1.5, 1.015e-2, 0.695)},
        "cow": {"pre": _ad_report(10.0, 1.00e-2, 0.700), "ft-fd": _ad_report(3.5, 1.01e-2, 0.699),
                "ft-polyfit": _ad_report(4.0, 1.03e-2, 0.680)},
    }
    runs = {"bunny": {"ft-polyfit": {"total_seconds": 120.0}}, "cow": {"ft-polyfit": {"total_seconds": 400.0}}}
    text = table2_markdown(shapes, runs)
    assert "- bunny: angle ratio 0.25, Chamfer +1.5 %, F-score -0.50 points, FD targets 2.00 deg, 120 s -> met" in text
    assert "- cow: angle ratio 0.40, Chamfer +3.0 %, F-score -2.00 points, FD targets 3.50 deg, 400 s -> " \
           "MISSED: angle, Chamfer, F-score, polyfit < FD, time" in text
    assert "All targets met on 1 of 2 shapes." in text


def test_side_by_side_tables_put_the_papers_rows_beside_hnfs(tmp_path):
    from hnf_cli.evaluation.paper_tables import PAPER_TABLE1, table1_side_by_side, table2_side_by_side

    reports = [_report(7.0, 1.2, 0.8, 0.4, 0.3), _report(5.0, 2.0, 2.5, 0.5, 0.6)]
    text = table1_side_by_side(reports, ["bunny", "cow"], "ngp", "light")
    lines = text.splitlines()
    assert "| AD | paper | 0.210 | 12.40 | 1.58 | 6.12 | - |" in lines
    assert "| AD | hnf | 0.100 | 6.00 | 94.00 | 97.00 | - |" in lines  # the means of the two reports
    assert "| Ours (polyfit) | paper | 0.050 | 2.80 | 42.92 | 67.90 | 0.89 |" in lines
    assert "| Ours (polyfit) | hnf | 0.028 | 1.65 | 98.35 | 99.17 | 0.45 |" in lines
    assert "| bunny | Ours (polyfit) | paper | 0.020 | 1.26 | 67.98 | 88.39 | 0.72 |" in lines  # the appendix row
    assert "cow |" not in text.split("The shapes in both")[1]
    assert set(PAPER_TABLE1) == {"ngp", "dense", "triplane"}
    evals = {"bunny": {"pre": _ad_report(6.0, 1.00e-2, 0.700), "ft-polyfit": _ad_report(1.5, 1.015e-2, 0.695)}}
    text2 = table2_side_by_side(evals, "dense", "light")
    assert "| - (pre-trained) | paper | 0.110 | 6.56 | 11.42 | 29.37 | 9.26e-04 | 89.83 |" in text2
    assert "| Ours (polyfit) | hnf (1 shapes) | 0.025 | 1.50 | 50.00 | 70.00 | 1.01e-02 | 69.50 |" in text2
    # the make step writes them into its table and draws the angles beside the paper's means
    paths = []
    for name, rep in zip(("bunny", "cow"), reports):
        path = tmp_path / f"{name}.eval.json"
        path.write_text(json.dumps(rep))
        paths.append(str(path))
    assert main(["table1", str(tmp_path / "t.md"), *paths, "--arch", "ngp", "--settings", "light run"]) == 0
    written = (tmp_path / "t.md").read_text()
    assert "## Beside the paper: Table 1, Instant NGP" in written and "light run; 100 evaluation points" in written
    assert (tmp_path / "t-angles.png").stat().st_size > 1000


def test_tables_script_names_a_missing_folder_in_one_line(tmp_path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(SCRIPT), "table1", str(tmp_path / "absent" / "t.md"),
                           str(tmp_path / "r.eval.json")], capture_output=True, text=True, timeout=120)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 1 and len(lines) == 1 and lines[0].startswith("error:"), done.stderr
    assert "Traceback" not in done.stderr
