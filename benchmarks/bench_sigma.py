"""`--sigma auto` / `adaptive` against a fine ground-truth sweep (the oracle), per shape (issue 16).

For each shape (a default `hnf train` field of a shared mesh, or a field trained on the analytic
torus) it measures at ``--eval-points`` ground-truth points:

* oracle: the smallest mean angle error (normals, linear fit) and mean RRE (mean curvature,
  quadratic fit) over a geometric sigma ladder (ratio 2^(1/4) for normals, 2^(1/2) for curvature);
* auto: the error at the sigma chosen by :func:`hnf_cli.operators.bandwidth.select_sigma` on
  the field's own zero level set (no ground truth), and the seconds the choice took;
* adaptive: the error with a sigma per point (:func:`~hnf_cli.operators.bandwidth.sigma_at`);
* Spearman: rank correlation between the fit's ``normal_uncertainty_deg`` at auto's sigma and
  the true per-point angle error;
* cost: the selection's seconds against the fit's own seconds on the evaluation points scaled
  to 65536 points (the work of `hnf normals --n 65536`; the ratio is measured in one process).

The criterion's two constants (``NORMALS_SHIFT``, ``CURVATURE_SHIFT``) were chosen on the
bunny's field only (a separate, finer ground-truth sweep; runs/ of issue 16); the bunny row is
measured and shown but marked as the calibration shape and left out of the summary line.

Results: one JSON per shape in ``--out`` (a rerun skips shapes already measured) and
``sigma.md``, the table of all of them.  Example::

    python benchmarks/bench_sigma.py --fields /work/fields --meshes /work/shared/meshes \\
        --torus runs/torus.ckpt --out runs/bench-sigma
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

CALIBRATION = "bunny"
"""The shape the criterion's constants were chosen on (not counted in the summary)."""
SHAPES = ("bunny", "cow", "fandisk", "hand", "homer", "nefertiti", "rocker-arm", "cheburashka")


def _truth(ckpt, name: str, mesh_dir: Path, eval_points: int):
    """Points (E, 3) in the field's frame, unit normals (E, 3) and mean curvature (E,) (field frame)."""
    if name == "torus":
        from hnf_cli.geometry.level_set import sample_zero_level_set
        from hnf_cli.geometry.shapes import make_shape

        shape = make_shape(ckpt.source["shape"], **ckpt.source.get("params", {}))
        pts = sample_zero_level_set(ckpt.field, eval_points, seed=7)
        return pts, shape.normals(pts.double()).numpy(), shape.mean_curvature(pts.double()).numpy()
    from hnf_cli.jobs.common import SILENT, load_truth

    truth = load_truth(ckpt, mesh_dir / f"{name}.obj", eval_points, 1, torch.device("cpu"), SILENT, False)
    return truth.points, truth.normals, truth.mean_curvature


def _angle(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    from hnf_cli.evaluation.metrics import angle_errors_deg

    return angle_errors_deg(pred, gt)


def measure(name: str, ckpt_path: Path, mesh_dir: Path, eval_points: int, compile_field: bool) -> dict:
    from scipy.stats import spearmanr

    from hnf_cli.evaluation.metrics import curvature_rre_mean
    from hnf_cli.fields.checkpoint import load_checkpoint
    from hnf_cli.jobs.common import maybe_compiled
    from hnf_cli.operators.bandwidth import SigmaSearch, select_sigma, sigma_at
    from hnf_cli.operators.curvature import mean_curvature
    from hnf_cli.operators.polyfit_stats import polyfit_with_uncertainty

    ckpt = load_checkpoint(ckpt_path, torch.device("cpu"))
    ckpt.field = maybe_compiled(ckpt.field, compile_field, 10**8)
    field = ckpt.field
    pts, normals, mean_h = _truth(ckpt, name, mesh_dir, eval_points)

    def fit(sigma, degree):
        return polyfit_with_uncertainty(field, pts, sigma=sigma, k=256, seed=3, degree=degree)

    def ang(sigma) -> tuple[float, object]:
        f = fit(sigma, 1)
        n = torch.nn.functional.normalize(f.gradient.double(), dim=-1).numpy()
        return float(_angle(n, normals).mean()), f

    def rre(sigma) -> float:
        f = fit(sigma, 2)
        return curvature_rre_mean(mean_curvature(f.gradient, f.hessian).double().numpy(), mean_h)

    row: dict = {"shape": name, "checkpoint": str(ckpt_path), "eval_points": int(len(pts))}
    ladder_n = np.geomspace(2.5e-3, 2e-2, 13)  # ratio 2^(1/4)
    ladder_c = np.geomspace(4e-3, 6.4e-2, 9)  # ratio 2^(1/2)
    t0 = time.perf_counter()
    errs_n = [ang(float(s))[0] for s in ladder_n]
    fit_seconds = (time.perf_counter() - t0) / len(ladder_n)
    errs_c = [rre(float(s)) for s in ladder_c]
    row["oracle_normals"] = {"sigma": float(ladder_n[int(np.argmin(errs_n))]), "ang_deg": float(min(errs_n)),
                             "curve": [[float(s), float(e)] for s, e in zip(ladder_n, errs_n)]}
    row["oracle_curvature"] = {"sigma": float(ladder_c[int(np.argmin(errs_c))]), "rre": float(min(errs_c)),
                               "curve": [[float(s), float(e)] for s, e in zip(ladder_c, errs_c)]}

    auto_n = select_sigma(field, options=SigmaSearch(target="normals"))
    err, f = ang(auto_n.sigma)
    per_point = _angle(torch.nn.functional.normalize(f.gradient.double(), dim=-1).numpy(), normals)
    row["auto_normals"] = {"sigma": auto_n.sigma, "ang_deg": err, "seconds": auto_n.seconds,
                           "warnings": auto_n.warnings, "criterion": auto_n.report()["curve"]}
    row["spearman"] = float(spearmanr(f.normal_uncertainty_deg.double().numpy(), per_point).statistic)
    auto_c = select_sigma(field, options=SigmaSearch(target="curvature"))
    row["auto_curvature"] = {"sigma": auto_c.sigma, "rre": rre(auto_c.sigma), "seconds": auto_c.seconds,
                             "warnings": auto_c.warnings, "criterion": auto_c.report()["curve"]}
    adaptive = select_sigma(field, options=SigmaSearch(target="normals", points=1024, per_point=True))
    point_sigma = sigma_at(adaptive, pts)
    row["adaptive_normals"] = {"ang_deg": ang(point_sigma)[0], "seconds": adaptive.seconds,
                               "point_sigma": adaptive.report()["point_sigma"]}
    fit65536 = fit_seconds * 65536 / len(pts)
    row["cost"] = {"fit_seconds_eval_points": fit_seconds, "fit_seconds_65536_scaled": fit65536,
                   "auto_fraction": auto_n.seconds / fit65536, "adaptive_fraction": adaptive.seconds / fit65536}
    row["load_average"] = os.getloadavg()
    return row


def table(rows: list[dict]) -> str:
    head = ("| shape | oracle sigma | oracle ang (deg) | auto sigma | auto ang | auto/oracle | adaptive ang | "
            "adaptive/oracle | oracle curv sigma | oracle RRE | auto curv sigma | auto RRE | auto/oracle RRE | "
            "Spearman | select s (normals / curv / adaptive) | auto cost | adaptive cost |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        on, oc, an, ac, ad = (r["oracle_normals"], r["oracle_curvature"], r["auto_normals"], r["auto_curvature"],
                              r["adaptive_normals"])
        name = r["shape"] + (" (calibration)" if r["shape"] == CALIBRATION else "")
        lines.append(
            f"| {name} | {on['sigma']:.4g} | {on['ang_deg']:.3f} | {an['sigma']:.4g} | {an['ang_deg']:.3f} | "
            f"{an['ang_deg'] / on['ang_deg']:.3f} | {ad['ang_deg']:.3f} | {ad['ang_deg'] / on['ang_deg']:.3f} | "
            f"{oc['sigma']:.4g} | {oc['rre']:.4f} | {ac['sigma']:.4g} | {ac['rre']:.4f} | "
            f"{ac['rre'] / oc['rre']:.3f} | {r['spearman']:.3f} | {an['seconds']:.0f} / {ac['seconds']:.0f} / "
            f"{ad['seconds']:.0f} | {100 * r['cost']['auto_fraction']:.0f} % | "
            f"{100 * r['cost']['adaptive_fraction']:.0f} % |")
    scored = [r for r in rows if r["shape"] != CALIBRATION]
    if scored:
        ratio_n = [r["auto_normals"]["ang_deg"] / r["oracle_normals"]["ang_deg"] for r in scored]
        ratio_c = [r["auto_curvature"]["rre"] / r["oracle_curvature"]["rre"] for r in scored]
        ratio_a = [r["adaptive_normals"]["ang_deg"] / r["oracle_normals"]["ang_deg"] for r in scored]
        lines.append("")
        lines.append(f"Summary without the calibration shape ({len(scored)} shapes): auto normals <= 1.05x oracle on "
                     f"{sum(x <= 1.05 for x in ratio_n)}, auto curvature <= 1.10x on "
                     f"{sum(x <= 1.10 for x in ratio_c)}, "
                     f"adaptive <= 0.95x on {sum(x <= 0.95 for x in ratio_a)} (worst {max(ratio_a):.2f}x), "
                     f"Spearman >= 0.5 on {sum(r['spearman'] >= 0.5 for r in scored)}.")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fields", type=Path, default=Path("/work/fields"), help="folder of NAME.ckpt")
    parser.add_argument("--meshes", type=Path, default=Path("../shared/meshes"), help="folder of NAME.obj")
    parser.add_argument("--torus", type=Path, default=None, help="a field trained by hnf train --shape torus")
    parser.add_argument("--shapes", default=",".join(SHAPES))
    parser.add_argument("--eval-points", type=int, default=512)
    parser.add_argument("--compile", action="store_true", help="evaluate the fields through torch.compile")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-sigma"))
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    args.out.mkdir(parents=True, exist_ok=True)
    jobs = [("torus", args.torus)] if args.torus is not None else []
    jobs += [(s, args.fields / f"{s}.ckpt") for s in args.shapes.split(",") if s]
    for name, path in jobs:
        out = args.out / f"{name}.json"
        if out.exists() or not path.exists():
            print(f"{name}: {'done' if out.exists() else 'no field yet'}", flush=True)
            continue
        started = time.perf_counter()
        row = measure(name, path, args.meshes, args.eval_points, args.compile)
        row["total_seconds"] = time.perf_counter() - started
        out.write_text(json.dumps(row, indent=1))
        print(f"{name}: {json.dumps({k: v for k, v in row.items() if k != 'oracle_normals'})[:400]}", flush=True)
    rows = [json.loads((args.out / f"{n}.json").read_text()) for n, _ in jobs if (args.out / f"{n}.json").exists()]
    (args.out / "sigma.md").write_text(table(rows))
    print(table(rows))


if __name__ == "__main__":
    main()
