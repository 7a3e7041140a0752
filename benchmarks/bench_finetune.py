"""Fine-tuning variants against the surface they keep (issue 20's calibration runs).

For each pre-trained field and each named variant of :class:`FinetuneConfig`, fine-tune
(compiled, no mesh: the members are judged by agreement with M's polynomial-fit normals)
and report, against the shape's mesh, on ground-truth points of ``--points-seed``:

- the AD normal angle before and after, and their ratio;
- Chamfer distance and F-score of the marching-cubes surface before and after;
- the mean |F| on the mesh's surface points (how far the zero level set moved);
- the fine-tuning wall time.

Calibrate on points (and Chamfer samples) of seed 1, report on seed 0, so that a
default chosen here is not judged on the points that chose it::

    python benchmarks/bench_finetune.py --fields runs/table2-ngp --shapes bunny,fandisk \\
        --variant paper=lam:3e-4 --variant anchored=lam:1e-3,surface_weight:10 \\
        --points-seed 1 -o benchmarks/results/finetune-calibration.jsonl

A variant is ``name=key:value,...`` over :class:`FinetuneConfig` fields (tuples as
``a/b``); ``name=`` alone is the default config.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import fields as dataclass_fields
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from hnf_cli.evaluation.evaluate import ground_truth_in_field
from hnf_cli.evaluation.ground_truth import cached_mesh_ground_truth, load_mesh_arrays
from hnf_cli.evaluation.metrics import normal_metrics
from hnf_cli.evaluation.surface import surface_metrics
from hnf_cli.fields.checkpoint import load_checkpoint
from hnf_cli.operators import autodiff_gradient
from hnf_cli.training.finetune import FinetuneConfig, finetune


def parse_variant(text: str) -> tuple[str, FinetuneConfig]:
    """``name=key:value,...`` -> (name, config)."""
    name, _, spec = text.partition("=")
    types = {f.name: f.type for f in dataclass_fields(FinetuneConfig)}
    overrides = {}
    for item in filter(None, spec.split(",")):
        key, _, value = item.partition(":")
        if key not in types:
            raise SystemExit(f"unknown FinetuneConfig field {key!r} in variant {name!r}")
        kind = str(types[key])
        if "tuple" in kind:
            overrides[key] = tuple(float(v) for v in value.split("/"))
        elif kind.startswith("int"):
            overrides[key] = int(value)
        elif kind.startswith("str"):
            overrides[key] = value
        else:
            overrides[key] = None if value == "none" else float(value)
    return name, replace(FinetuneConfig(), **overrides)


def field_metrics(field, truth, ref_vertices, faces, *, resolution: int, seed: int) -> dict:
    """AD angle on the ground-truth points, surface metrics, mean |F| on the mesh."""
    grad = autodiff_gradient(field, truth.points)
    normals = normal_metrics(grad.detach().double().numpy(), truth.normals)
    with torch.no_grad():
        drift = float(field(truth.points).abs().mean())
    surface = surface_metrics(field, ref_vertices, faces, resolution=resolution, seed=seed)
    return {"ang_deg": float(normals["ang_deg"]), "chamfer": surface["chamfer"], "fscore": surface["fscore"],
            "mean_abs_f": drift}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fields", default="runs/table2-ngp",
                        help="folder of SHAPE.ckpt (or make table2's SHAPE.pre.ckpt) pre-trained fields")
    parser.add_argument("--meshes", default="../shared/meshes")
    parser.add_argument("--shapes", default="bunny")
    parser.add_argument("--variant", action="append", default=[], help="name=key:value,... (repeatable)")
    parser.add_argument("--points-seed", type=int, default=1, help="seed of the ground-truth points and Chamfer")
    parser.add_argument("--eval-points", type=int, default=8192)
    parser.add_argument("--mc-resolution", type=int, default=128)
    parser.add_argument("-o", "--output", default="benchmarks/results/finetune-variants.jsonl")
    args = parser.parse_args(argv)
    variants = [parse_variant(v) for v in (args.variant or ["default="])]
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    for shape in args.shapes.split(","):
        ckpt_path = Path(args.fields) / f"{shape}.ckpt"
        if not ckpt_path.exists():  # make table2's naming
            ckpt_path = Path(args.fields) / f"{shape}.pre.ckpt"
        mesh = Path(args.meshes) / f"{shape}.obj"
        if not ckpt_path.exists() or not mesh.exists():
            print(f"skip {shape}: {ckpt_path} or {mesh} missing", file=sys.stderr)
            continue
        ckpt = load_checkpoint(ckpt_path)
        truth = ground_truth_in_field(ckpt, cached_mesh_ground_truth(mesh, n_samples=args.eval_points,
                                                                     seed=args.points_seed))
        vertices, faces = load_mesh_arrays(mesh)
        ref = (vertices - np.asarray(ckpt.center)) * ckpt.scale
        pre = field_metrics(ckpt.field, truth, ref, faces, resolution=args.mc_resolution, seed=args.points_seed)
        print(f"{shape} pre: {pre}", file=sys.stderr)
        for name, config in variants:
            start = time.perf_counter()
            result = finetune(ckpt, replace(config, eval_every=config.steps, curve_points=512),
                              compile_field=True)
            seconds = time.perf_counter() - start
            post = field_metrics(result.field, truth, ref, faces, resolution=args.mc_resolution,
                                 seed=args.points_seed)
            best = result.members[result.best_index]
            row = {"shape": shape, "arch": ckpt.config.arch, "variant": name, "seconds": seconds,
                   "targets_seconds": best.targets_seconds, "train_seconds": best.train_seconds,
                   "threads": os.environ.get("OMP_NUM_THREADS", "unset"), "load": os.getloadavg()[0],
                   "points_seed": args.points_seed, "pre": pre, "post": post,
                   "angle_ratio": post["ang_deg"] / pre["ang_deg"],
                   "chamfer_change": post["chamfer"] / pre["chamfer"] - 1,
                   "fscore_change_points": 100 * (post["fscore"] - pre["fscore"]),
                   "config": {k: v for k, v in vars(config).items()}}
            print(f"{shape} {name}: angle x{row['angle_ratio']:.3f}, Chamfer {100 * row['chamfer_change']:+.2f} %, "
                  f"F {row['fscore_change_points']:+.2f} pt, |F| {pre['mean_abs_f']:.2e} -> "
                  f"{post['mean_abs_f']:.2e}, {seconds:.0f} s", file=sys.stderr, flush=True)
            with out.open("a") as handle:
                handle.write(json.dumps(row) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
