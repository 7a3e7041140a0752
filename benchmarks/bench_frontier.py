"""Accuracy per evaluation of the polynomial fit: error against samples per point, per sampler (issue 32).

    python benchmarks/bench_frontier.py --fields runs/table1-ngp --meshes ../shared/meshes
        [--shapes bunny,cow,...] [--torus runs/torus.ckpt] [--points 4096] [--points-seed 0]
        [--seeds 2] [--ks 16,32,64,128,256] [--samplers iid,sobol,...] [--targets normals,curvature]
        [--best-sigma] [--quick] [--out benchmarks/results/frontier]

For every field (``FIELDS/SHAPE.ckpt`` fitted to ``MESHES/SHAPE.obj``, and the analytic torus
field ``--torus``), on ``--points`` ground-truth surface points (area-uniform mesh samples
of ``--points-seed``, or exact torus points), and for every sampler and k:

- normals: the linear fit's gradient (``polyfit_gradient``, degree 1) at sigma 0.01, scored
  by the mean angle to the true normals;
- curvature: the quadratic fit's mean curvature (``curvature(..., "mean")``) at sigma 0.01,
  scored by the mean relative error (RRE) against the mesh's cotangent curvature (the
  exact one on the torus);
- gad (``--targets gad``): GAD's normals (the mean of k autodiff gradients) at its default
  sigma 5e-3, scored as the normals;

each averaged over ``--seeds`` seeds. The cost of a fit is k field evaluations per point.
``--best-sigma`` adds a second sigma per shape and target: the best of a ladder at the
reference setting (iid, k = 256, seed 0).

The reference is today's default, iid k = 256. Rows give each (sampler, k)'s error and its
ratio to the reference on the same shape and sigma; the summary gives, per (sampler, k), the
geometric mean and the worst of those ratios over the shapes. Writes ``<out>.json``,
``<out>.md`` and ``<out>.png`` (ratio to the reference against evaluations per point). Each row is
also appended to ``<out>.rows.jsonl`` as it is measured; a re-run with the same ``--out`` keeps
those rows and measures only the missing ones (delete the file to start over).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hnf_cli.evaluation.evaluate import ground_truth_in_field
from hnf_cli.evaluation.ground_truth import cached_mesh_ground_truth
from hnf_cli.evaluation.metrics import curvature_metrics, normal_metrics
from hnf_cli.fields.checkpoint import load_checkpoint
from hnf_cli.methods import METHODS
from hnf_cli.operators import curvature, gaussian_autodiff_gradient
from hnf_cli.operators.polyfit import polyfit_gradient

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import environment, write_report  # noqa: E402

SIGMA = 1e-2
REFERENCE = ("iid", 256)
SAMPLERS = ("iid", "sobol", "shared", "antithetic", "sobol-antithetic", "spherical")
LADDER = (0.0025, 0.0035, 0.005, 0.007, 0.01, 0.014, 0.02, 0.028)


@dataclass
class Case:
    """One field with ground truth at surface points, in the field's normalised frame."""

    name: str
    field: torch.nn.Module
    points: torch.Tensor
    normals: np.ndarray
    mean_curvature: np.ndarray


def load_cases(args: argparse.Namespace) -> list[Case]:
    cases = []
    for shape in args.shapes:
        ckpt = load_checkpoint(args.fields / f"{shape}.ckpt")
        truth = ground_truth_in_field(ckpt, cached_mesh_ground_truth(args.meshes / f"{shape}.obj",
                                                                     n_samples=args.points, seed=args.points_seed))
        cases.append(Case(shape, ckpt.field.eval().requires_grad_(False), truth.points, truth.normals,
                          truth.mean_curvature))
    if args.torus is not None:
        from hnf_cli.geometry.shapes import make_shape, sample_shape_surface

        ckpt = load_checkpoint(args.torus)
        shape = make_shape(ckpt.source["shape"], **ckpt.source.get("params", {}))
        pts = sample_shape_surface(shape, args.points, torch.Generator().manual_seed(1000 + args.points_seed))
        x = pts.double()
        cases.append(Case("torus", ckpt.field.eval().requires_grad_(False), pts.float(), shape.normals(x).numpy(),
                          shape.mean_curvature(x).numpy()))
    return cases


def error(case: Case, target: str, sampler: str, k: int, sigma: float, seed: int) -> float:
    """Mean angle (deg, normals and gad) or mean RRE (curvature) of one fit."""
    if target == "gad":
        g = gaussian_autodiff_gradient(case.field, case.points, sigma=sigma, k=k, sampler=sampler, seed=seed)
        return normal_metrics(g.detach().double().numpy(), case.normals)["ang_deg"]
    with torch.no_grad():
        if target == "normals":
            g = polyfit_gradient(case.field, case.points, sigma=sigma, k=k, sampler=sampler, seed=seed)
            return normal_metrics(g.double().numpy(), case.normals)["ang_deg"]
        h, _ = curvature(case.field, case.points, "mean", "polyfit", sigma=sigma, k=k, sampler=sampler, seed=seed)
        return curvature_metrics(h.double().numpy(), case.mean_curvature)["rre_mean"]


def seeds_for(sampler: str, seeds: int) -> list[int]:
    return list(range(seeds))


def best_sigma(case: Case, target: str) -> tuple[float, dict[str, float]]:
    """The ladder's best sigma at the reference setting (seed 0) and the ladder's errors."""
    curve = {f"{s:g}": error(case, target, *REFERENCE, s, 0) for s in LADDER}
    best = min(curve, key=curve.get)
    return float(best), curve


def row_key(row: dict) -> tuple:
    return row["shape"], row["target"], row["sigma_label"], row["sampler"], row["k"]


def load_rows(path: Path) -> list[dict]:
    """Rows an earlier, interrupted run of the same ``--out`` appended (one JSON object a line)."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def measure(cases: list[Case], args: argparse.Namespace, rows_path: Path) -> list[dict]:
    """Every (shape, target, sigma, sampler, k) row; rows already in ``rows_path`` are kept, not re-measured."""
    rows = load_rows(rows_path)
    done = {row_key(r): r for r in rows}
    for case in cases:
        for target in args.targets:
            sigmas = [("default", METHODS["gad"].default if target == "gad" else SIGMA)]
            ladder = None
            if args.best_sigma:
                earlier = [r for r in rows if (r["shape"], r["target"], r["sigma_label"])
                           == (case.name, target, "best")]
                if earlier:
                    best, ladder = earlier[0]["sigma"], earlier[0].get("ladder")
                else:
                    best, ladder = best_sigma(case, target)
                sigmas.append(("best", best))
            for label, sigma in sigmas:
                for sampler in args.samplers:
                    for k in args.ks:
                        if (case.name, target, label, sampler, k) in done:
                            continue
                        started = time.perf_counter()
                        errs = [error(case, target, sampler, k, sigma, seed) for seed in seeds_for(sampler, args.seeds)]
                        row = {"shape": case.name, "target": target, "sigma_label": label, "sigma": sigma,
                               "sampler": sampler, "k": k, "evaluations": k, "error": statistics.fmean(errs),
                               "error_seeds": errs, "seconds": (time.perf_counter() - started) / len(errs)}
                        if ladder is not None and label == "best":
                            row["ladder"] = ladder
                        rows.append(row)
                        with rows_path.open("a") as f:
                            f.write(json.dumps(row) + "\n")
                        print(f"  {case.name:<12} {target:<9} {label:<7} sigma={sigma:<7g} {sampler:<16} k={k:<4}"
                              f" {row['error']:.4f} ({row['seconds']:.1f} s)", flush=True)
    return rows


def analyse(rows: list[dict]) -> dict:
    """Ratios to the reference per (shape, target, sigma) and their summary per (sampler, k)."""
    ref = {(r["shape"], r["target"], r["sigma_label"]): r["error"] for r in rows
           if (r["sampler"], r["k"]) == REFERENCE}
    for r in rows:
        base = ref.get((r["shape"], r["target"], r["sigma_label"]))
        r["ratio"] = r["error"] / base if base else float("nan")
    summary = []
    keys = sorted({(r["target"], r["sigma_label"], r["sampler"], r["k"]) for r in rows})
    for target, label, sampler, k in keys:
        ratios = [r["ratio"] for r in rows if (r["target"], r["sigma_label"], r["sampler"], r["k"]) ==
                  (target, label, sampler, k) and math.isfinite(r["ratio"])]
        if not ratios:
            continue
        summary.append({"target": target, "sigma_label": label, "sampler": sampler, "k": k, "shapes": len(ratios),
                        "geomean_ratio": math.exp(statistics.fmean(math.log(x) for x in ratios)),
                        "worst_ratio": max(ratios), "best_ratio": min(ratios),
                        "at_most_0.85": sum(x <= 0.85 for x in ratios), "at_most_1.02": sum(x <= 1.02 for x in ratios)})
    return {"reference": list(REFERENCE), "summary": summary}


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    panels = sorted({(r["target"], r["sigma_label"]) for r in rows},
                    key=lambda p: (p[0] != "normals", p[1] != "default"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.0), dpi=110, squeeze=False)
    for ax, (target, label) in zip(axes[0], panels):
        for sampler, marker in zip(result["meta"]["samplers"], "osD^vP"):
            mine = [s for s in result["analysis"]["summary"] if (s["target"], s["sigma_label"], s["sampler"]) ==
                    (target, label, sampler)]
            mine.sort(key=lambda s: s["k"])
            if not mine:
                continue
            x = [s["k"] for s in mine]
            ax.plot(x, [s["geomean_ratio"] for s in mine], marker=marker, label=sampler)
            ax.fill_between(x, [s["best_ratio"] for s in mine], [s["worst_ratio"] for s in mine], alpha=0.08)
        ax.axhline(1.0, color="k", lw=0.8)
        ax.axhline(0.85, color="tab:green", lw=0.6, ls="--")
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ks = result["meta"]["ks"]
        ax.set_xticks(ks, [str(k) for k in ks])
        ax.set_xlabel("field evaluations per point (k)")
        ax.set_ylabel("error / error of iid k = 256")
        metric = "mean angle" if target == "normals" else "mean-curvature RRE"
        ax.set_title(f"{target} ({metric}), sigma {label}", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"Accuracy per evaluation: geometric mean over {len(result['meta']['shapes'])} shapes (band: best to "
                 f"worst shape), {result['meta']['points']} points per shape, seeds {result['meta']['seeds']}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def markdown(result: dict) -> str:
    meta = result["meta"]
    lines = [f"Accuracy per evaluation ({meta['date']}, {meta['points']} points of seed {meta['points_seed']} per "
             f"shape, fit seeds {meta['seeds']}, shapes {', '.join(meta['shapes'])}"
             f"{'; QUICK smoke run' if meta.get('quick') else ''}). Ratios are to iid k = 256 on the same shape and "
             f"sigma. Plot: `{meta['plot']}`.", "",
             "| target | sigma | sampler | k | geomean ratio | worst | best | shapes <= 0.85 | shapes <= 1.02 |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in result["analysis"]["summary"]:
        lines.append(f"| {s['target']} | {s['sigma_label']} | {s['sampler']} | {s['k']} | {s['geomean_ratio']:.3f} | "
                     f"{s['worst_ratio']:.3f} | {s['best_ratio']:.3f} | {s['at_most_0.85']}/{s['shapes']} | "
                     f"{s['at_most_1.02']}/{s['shapes']} |")
    lines += ["", "| shape | target | sigma | sampler | k | error | ratio |", "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['shape']} | {r['target']} | {r['sigma_label']} {r['sigma']:g} | {r['sampler']} | {r['k']} "
                     f"| {r['error']:.4f} | {r['ratio']:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fields", type=Path, default=Path("runs/table1-ngp"))
    parser.add_argument("--meshes", type=Path, default=Path("../shared/meshes"))
    parser.add_argument("--shapes", default=None, help="comma-separated (default: every MESHES/*.obj with a field)")
    parser.add_argument("--torus", type=Path, default=None, help="an hnf train --shape torus checkpoint")
    parser.add_argument("--points", type=int, default=4096)
    parser.add_argument("--points-seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--ks", default="16,32,64,128,256")
    parser.add_argument("--samplers", default=",".join(SAMPLERS))
    parser.add_argument("--targets", default="normals,curvature")
    parser.add_argument("--best-sigma", action="store_true", help="also at each shape's best sigma of a ladder")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="smoke run: 512 points, 1 seed, k 32 and 256")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/frontier"))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.quick:
        args.points, args.seeds, args.ks = min(args.points, 512), 1, "32,256"
    args.ks = sorted({int(k) for k in args.ks.split(",")} | {REFERENCE[1]})
    args.samplers = [s for s in args.samplers.split(",") if s]
    if REFERENCE[0] not in args.samplers:
        args.samplers.insert(0, REFERENCE[0])
    args.targets = [t for t in args.targets.split(",") if t]
    if args.shapes is None:
        args.shapes = sorted(p.stem for p in args.meshes.glob("*.obj") if (args.fields / f"{p.stem}.ckpt").exists())
    else:
        args.shapes = [s for s in args.shapes.split(",") if s]
    t0 = time.perf_counter()
    cases = load_cases(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows = measure(cases, args, args.out.with_suffix(".rows.jsonl"))
    png = args.out.with_suffix(".png")
    result = {"meta": {"fields": str(args.fields), "meshes": str(args.meshes), "shapes": [c.name for c in cases],
                       "points": args.points, "points_seed": args.points_seed, "seeds": list(range(args.seeds)),
                       "ks": args.ks, "samplers": args.samplers, "targets": args.targets, "sigma": SIGMA,
                       "quick": bool(args.quick), "plot": str(png), **environment()},
              "rows": rows, "analysis": analyse(rows)}
    result["meta"]["total_seconds"] = time.perf_counter() - t0
    plot(result, png)
    write_report(args.out, result, markdown(result))


if __name__ == "__main__":
    sys.exit(main())
