"""sigma chosen against a reference (``--sigma auto --reference``, issue 34), against the ground-truth oracle.

    python benchmarks/bench_sigma_reference.py --fields runs/table1-ngp --meshes ../shared/meshes
        [--shapes a,b] [--torus runs/torus.ckpt] [--points-seed 0] [--calibrate]
        [--out benchmarks/results/sigma-reference]

For every field (``FIELDS/SHAPE.ckpt`` fitted to ``MESHES/SHAPE.obj``; the analytic torus
field ``--torus``):

- the oracle: the default fit's mean angle error (normals) and mean RRE (mean curvature)
  against the mesh's ground truth at 4096 surface points of ``--points-seed``, on a fine
  ladder of 25 sigma from 1.5e-3 to 5e-2; its minimum is the yardstick;
- three references, as a user holds them: ``dense`` (the mesh's vertices subsampled to
  20,000, Gaussian noise of 0.2 % of the bounding-box diagonal, 1 % outliers uniform in the
  box, no normals), ``sparse`` (5,000 points, 0.5 %, 5 %) and ``source`` (the training
  mesh: area-uniform samples with face normals and cotangent curvature); on the torus the
  vertices are exact surface samples and the source its exact shape;
- for each, :func:`~hnf_cli.operators.reference_sigma.select_sigma_from_reference`'s sigma, and
  the oracle's error at it over the oracle's minimum (the targets: 1.05x / 1.10x dense,
  1.10x sparse, 1.02x source), plus its seconds against ``hnf normals --n 65536``'s.

``--calibrate`` instead tries the criterion's settings (``--neighbours`` 8 / 16 / 32, ``--trims``
0 / 0.2 / 0.5) on the given shapes and prints each setting's worst ratio and the oracle's
curvature sigma over its normals sigma per shape (:data:`CURVATURE_FROM_NORMALS`) (choose them on shapes that are
not reported: the calibration shapes of benchmarks/calibration_shapes.py).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from hnf_cli.evaluation.evaluate import ground_truth_in_field
from hnf_cli.evaluation.ground_truth import cached_mesh_ground_truth, load_mesh_arrays, mesh_ground_truth
from hnf_cli.evaluation.metrics import curvature_metrics, normal_metrics
from hnf_cli.fields.checkpoint import load_checkpoint
from hnf_cli.operators import curvature, polyfit_gradient
from hnf_cli.operators.reference_sigma import ReferenceSearch, select_sigma_from_reference

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_report  # noqa: E402

ORACLE = np.geomspace(1.5e-3, 5e-2, 25)
REFERENCES = {"dense": (20000, 0.002, 0.01), "sparse": (5000, 0.005, 0.05)}
TARGETS = {("dense", "normals"): 1.05, ("dense", "curvature"): 1.10, ("sparse", "normals"): 1.10,
           ("sparse", "curvature"): 1.10, ("source", "normals"): 1.02, ("source", "curvature"): 1.02}


def oracle_error(field, truth, target: str, sigma: float) -> float:
    with torch.no_grad():
        if target == "normals":
            g = polyfit_gradient(field, truth["points"], sigma=sigma, seed=0)
            return normal_metrics(g.double().numpy(), truth["normals"])["ang_deg"]
        h, _ = curvature(field, truth["points"], "mean", "polyfit", sigma=sigma, seed=0)
        return curvature_metrics(h.double().numpy(), truth["mean_curvature"])["rre_mean"]


def noisy_cloud(vertices: np.ndarray, count: int, noise: float, outliers: float, rng: np.random.Generator,
                ) -> np.ndarray:
    """``count`` points: vertices (with repeats if there are fewer) plus Gaussian noise of ``noise`` x the
    box diagonal, a share ``outliers`` of them replaced by uniform points in the box."""
    low, high = vertices.min(0), vertices.max(0)
    diagonal = float(np.linalg.norm(high - low))
    pick = rng.choice(len(vertices), size=count, replace=len(vertices) < count)
    cloud = vertices[pick] + rng.normal(scale=noise * diagonal, size=(count, 3))
    bad = rng.random(count) < outliers
    cloud[bad] = rng.uniform(low, high, size=(int(bad.sum()), 3))
    return cloud


def shape_case(args, shape: str):
    """(field, ckpt, truth in the field frame, vertices, source reference) of a mesh shape or the torus."""
    if shape == "torus":
        from hnf_cli.geometry.shapes import make_shape, sample_shape_surface

        ckpt = load_checkpoint(args.torus)
        surface = make_shape(ckpt.source["shape"], **ckpt.source.get("params", {}))
        pts = sample_shape_surface(surface, args.oracle_points,
                                   torch.Generator().manual_seed(1000 + args.points_seed)).double()
        truth = {"points": pts.float(), "normals": surface.normals(pts).numpy(),
                 "mean_curvature": surface.mean_curvature(pts).numpy()}
        vertices = sample_shape_surface(surface, 20000, torch.Generator().manual_seed(77)).double()
        source = {"points": vertices.numpy(), "normals": surface.normals(vertices).numpy(),
                  "mean_curvature": surface.mean_curvature(vertices).numpy()}
        return ckpt.field.eval(), ckpt, truth, vertices.numpy() / ckpt.scale + np.asarray(ckpt.center), source
    ckpt = load_checkpoint(args.fields / f"{shape}.ckpt")
    mesh = args.meshes / f"{shape}.obj"
    gt = ground_truth_in_field(ckpt, cached_mesh_ground_truth(mesh, n_samples=args.oracle_points,
                                                              seed=args.points_seed))
    truth = {"points": gt.points, "normals": gt.normals, "mean_curvature": gt.mean_curvature}
    vertices, faces = load_mesh_arrays(mesh)
    samples = mesh_ground_truth(vertices, faces, n_samples=20000, seed=91)
    source = {"points": (samples["points"] - np.asarray(ckpt.center)) * ckpt.scale, "normals": samples["normals"],
              "mean_curvature": samples["mean_curvature"] / ckpt.scale}
    return ckpt.field.eval(), ckpt, truth, vertices, source


def choose(field, ckpt, kind: str, vertices: np.ndarray, source: dict, target: str, search: ReferenceSearch,
           rng: np.random.Generator):
    if kind == "source":
        pts, normals, curv = source["points"], source["normals"], source["mean_curvature"]
    else:
        count, noise, outliers = REFERENCES[kind]
        cloud = noisy_cloud(vertices, count, noise, outliers, rng)
        pts, normals, curv = (cloud - np.asarray(ckpt.center)) * ckpt.scale, None, None
    return select_sigma_from_reference(field, torch.from_numpy(np.asarray(pts)).float(), normals, curv,
                                       search=ReferenceSearch(**{**search.__dict__, "target": target}),
                                       reference={"kind": "mesh" if kind == "source" else "point cloud"})


def hnf_normals_seconds(checkpoint: Path, workdir: Path) -> float:
    """Wall time of ``hnf normals CKPT --n 65536`` at the defaults (fresh process)."""
    workdir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    subprocess.run([sys.executable, "-m", "hnf_cli", "normals", str(checkpoint), "--n", "65536", "-o",
                    str(workdir / "n.h5"), "--force", "--quiet"], check=True)
    return time.perf_counter() - started


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fields", type=Path, default=Path("runs/table1-ngp"))
    parser.add_argument("--meshes", type=Path, default=Path("../shared/meshes"))
    parser.add_argument("--shapes", default=None)
    parser.add_argument("--torus", type=Path, default=None)
    parser.add_argument("--points-seed", type=int, default=0)
    parser.add_argument("--calibrate", action="store_true")
    parser.add_argument("--oracle-steps", type=int, default=len(ORACLE), help="sigma of the oracle's ladder")
    parser.add_argument("--oracle-points", type=int, default=4096, help="ground-truth points of the oracle")
    parser.add_argument("--kinds", default="dense,sparse,source", help="the references to try (report)")
    parser.add_argument("--neighbours", default="8,16,32", help="--calibrate: the PCA neighbourhoods tried")
    parser.add_argument("--trims", default="0,0.2,0.5", help="--calibrate: the trimmed shares tried")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/sigma-reference"))
    args = parser.parse_args(argv)
    shapes = ([s for s in args.shapes.split(",") if s] if args.shapes else
              sorted(p.stem for p in args.meshes.glob("*.obj") if (args.fields / f"{p.stem}.ckpt").exists()))
    if args.torus is not None:
        shapes.append("torus")
    settings = ([ReferenceSearch(neighbours=int(n), trim=float(t)) for n in args.neighbours.split(",")
                 for t in args.trims.split(",")] if args.calibrate else [ReferenceSearch()])
    oracle = np.geomspace(ORACLE[0], ORACLE[-1], args.oracle_steps)
    rows, oracle_sigmas = [], {}
    for shape in shapes:
        field, ckpt, truth, vertices, source = shape_case(args, shape)
        for target in ("normals", "curvature"):
            errors = [oracle_error(field, truth, target, float(s)) for s in oracle]
            best = int(np.argmin(errors))
            oracle_sigmas[(shape, target)] = float(oracle[best])
            # calibration: the criterion's settings on the clouds' normals (a cloud's curvature sigma is the
            # normals' one scaled by the oracle ratio measured here)
            kinds = (("dense", "sparse") if target == "normals" else ()) if args.calibrate else \
                tuple(k for k in args.kinds.split(",") if k)
            for kind in kinds:
                for search in settings:
                    choice = choose(field, ckpt, kind, vertices, source, target, search,
                                    np.random.default_rng(hash((shape, kind)) % 2**32))
                    chosen = oracle_error(field, truth, target, choice.sigma)
                    row = {"shape": shape, "target": target, "reference": kind, "neighbours": search.neighbours,
                           "trim": choice.reference.get("trim", search.trim), "oracle_sigma": float(oracle[best]),
                           "oracle_error": errors[best],
                           "sigma": choice.sigma, "error": chosen, "ratio": chosen / errors[best],
                           "seconds": choice.seconds, "rule": choice.rule, "points_used": choice.points_used,
                           "target_ratio": TARGETS[(kind, target)]}
                    rows.append(row)
                    print(f"  {shape:<12} {target:<9} {kind:<6} n={search.neighbours:<2} trim={row['trim']!s:<4} "
                          f"sigma {choice.sigma:.4g} (oracle {oracle[best]:.4g}) ratio {row['ratio']:.3f} "
                          f"{choice.seconds:.1f} s", flush=True)
    result = {"meta": {"shapes": shapes, "points_seed": args.points_seed, "calibrate": args.calibrate,
                       "date": time.strftime("%Y-%m-%d %H:%M"), "torch_threads": torch.get_num_threads()},
              "rows": rows}
    lines = []
    if args.calibrate:
        ratios = [oracle_sigmas[(s, "curvature")] / oracle_sigmas[(s, "normals")] for s in shapes]
        result["meta"]["curvature_over_normals_sigma"] = ratios
        lines += [f"Oracle curvature sigma / normals sigma per shape: {', '.join(f'{r:.2f}' for r in ratios)} "
                  f"(geometric mean {np.exp(np.mean(np.log(ratios))):.2f}).", "",
                  "| neighbours | trim | worst ratio dense normals | mean dense | worst sparse normals | mean sparse |",
                  "|---|---|---|---|---|---|"]
        for search in settings:
            mine = [r for r in rows if (r["neighbours"], r["trim"]) == (search.neighbours, search.trim)]
            dense = [r["ratio"] for r in mine if r["reference"] == "dense"]
            sparse = [r["ratio"] for r in mine if r["reference"] == "sparse"]
            lines.append(f"| {search.neighbours} | {search.trim} | {max(dense):.3f} | {np.mean(dense):.3f} | "
                         f"{max(sparse):.3f} | {np.mean(sparse):.3f} |")
    else:
        seconds = hnf_normals_seconds(args.fields / f"{shapes[0]}.ckpt", Path("runs/bench-sigma-reference"))
        result["meta"]["hnf_normals_65536_seconds"] = seconds
        lines += [f"Reference sigma against the oracle ({result['meta']['date']}; oracle: {args.oracle_steps} sigma on "
                  f"{args.oracle_points} ground-truth points "
                  f"of seed {args.points_seed}; `hnf normals {shapes[0]} --n 65536` took {seconds:.1f} s).", "",
                  "| shape | target | reference | chosen sigma | oracle sigma | error ratio | target | met | seconds |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            met = "yes" if r["ratio"] <= r["target_ratio"] else "no"
            lines.append(f"| {r['shape']} | {r['target']} | {r['reference']} | {r['sigma']:.4g} | "
                         f"{r['oracle_sigma']:.4g} | {r['ratio']:.3f} | {r['target_ratio']} | {met} | "
                         f"{r['seconds']:.1f} |")
    write_report(args.out, result, "\n".join(lines))
    print(json.dumps(result["meta"]))


if __name__ == "__main__":
    main()
