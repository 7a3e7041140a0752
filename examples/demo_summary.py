"""The few lines `make demo` ends with: what the demo measured and where its files are.

    python examples/demo_summary.py OUTDIR

Reads the reports that examples/quickstart.sh left in OUTDIR (train.json and the
*.report.json files beside the outputs); standard library only, so it is instant.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _load(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"error: cannot read {path} ({exc}); run the demo first: make demo") from exc


def summary(out: Path) -> str:
    train = _load(out / "train.json")
    ad = _load(out / "normals-ad.report.json")
    fit = _load(out / "normals-polyfit.report.json")
    curv = _load(out / "mean-curvature.report.json")
    ad_err = ad["accuracy"]["normals"]
    fit_err = fit["accuracy"]["normals"]
    rre = curv["accuracy"]["mean_curvature"]["rre_mean"]
    ratio = ad_err["ang_deg"] / fit_err["ang_deg"] if fit_err["ang_deg"] > 0 else float("inf")
    s = fit["settings"]
    lines = [
        "",
        f"hnf demo: a hash-grid field fitted to the exact torus SDF ({out}/)",
        "",
        f"  training         {train['seconds']:.0f} s, held-out SDF error {train['sdf_mae_holdout']:.1e}",
        f"  normals          mean angle to the exact torus normals, {fit['points']} points on the surface:",
        f"    autodiff         {ad_err['ang_deg']:6.2f} deg  ({ad_err['aa1']:.0f} % of points within 1 deg)",
        f"    polynomial fit   {fit_err['ang_deg']:6.2f} deg  ({fit_err['aa1']:.0f} % within 1 deg;"
        f" sigma {s['sigma']:g}, k {s['k']}): {ratio:.1f}x more accurate",
        f"  mean curvature   polynomial fit, sigma {curv['settings']['sigma']:g}: mean relative error {rre:.3f}"
        " against the exact torus",
        "",
        f"  files in {out}/",
        "    torus.ckpt            the field: hnf normals / curvature / render, or hnf_cli.load_field in Python",
        "    normals-polyfit.ply   points with polynomial-fit normals: open in MeshLab (or CloudCompare)",
        "    mean-curvature.ply    points coloured by mean curvature: open in MeshLab",
        "    normals-ad.h5         points with autodiff normals (HDF5: h5py, HDFView)",
        "    *.report.json         each step's settings, timings and errors (JSON text)",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    if len(sys.argv) != 2:
        raise SystemExit(__doc__)
    print(summary(Path(sys.argv[1])))


if __name__ == "__main__":
    main()
