"""examples/demo_summary.py: the summary `make demo` ends with, from the reports it left."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "demo_summary.py"


def _reports(folder: Path) -> None:
    settings = {"sigma": 0.01, "k": 256}
    (folder / "train.json").write_text(json.dumps({"seconds": 98.6, "sdf_mae_holdout": 3.2e-4}))
    for name, ang, aa1 in (("normals-ad", 4.05, 12.0), ("normals-polyfit", 0.5, 90.0)):
        report = {"points": 4096, "settings": settings, "accuracy": {"normals": {"ang_deg": ang, "aa1": aa1}}}
        (folder / f"{name}.report.json").write_text(json.dumps(report))
    report = {"settings": {"sigma": 0.02}, "accuracy": {"mean_curvature": {"rre_mean": 0.031}}}
    (folder / "mean-curvature.report.json").write_text(json.dumps(report))


def test_summary_reads_the_reports(tmp_path: Path):
    _reports(tmp_path)
    run = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True, check=True)
    out = run.stdout
    assert "4.05 deg" in out and "0.50 deg" in out and "8.1x more accurate" in out
    assert "mean relative error 0.031" in out
    assert "MeshLab" in out and "torus.ckpt" in out
    assert len(out.splitlines()) <= 20  # short: readable at a glance


def test_summary_without_a_demo_run_says_what_to_do(tmp_path: Path):
    run = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)
    assert run.returncode != 0
    assert "make demo" in run.stderr and "Traceback" not in run.stderr
