"""Where a fine-tuned field settles against its targets (issue 20's diagnostics).

For a pre-trained field M and its polynomial-fit fine-tuned copy F (``hnf finetune``),
measured on M's zero level set without any mesh:

- the angle between F's AD gradient and the fine-tuning's targets (M's linear fit at
  ``--sigma``, ``--k`` shared-stencil samples), at points of the fine-tuning's own pool
  (the pool is rebuilt from ``--pool-seed``, the ``--seed`` of the fine-tuning run) and at
  fresh level-set points: equal angles mean the field is not failing to generalise from
  its pool;
- the same angle for M's AD gradient (where fine-tuning started);
- F's values on M's zero level set (how far the surface moved, signed) against the
  smoothing offset ``sigma^2 / 2 * Laplacian(M)`` (the Laplacian by a quadratic fit at
  ``2 sigma``), by which the zero level set of M smoothed by N(0, sigma^2 I), whose
  gradient the targets are, lies off M's.

Normalised frame throughout. Example::

    python benchmarks/bench_finetune_targets.py --pre runs/table2-ngp/bunny.pre.ckpt \\
        --tuned runs/table2-ngp/bunny.ft-polyfit.ckpt --pool-seed 1
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
import torch

from hnf_cli.evaluation.metrics import angle_errors_deg
from hnf_cli.fields.checkpoint import load_checkpoint
from hnf_cli.operators import autodiff_gradient, polyfit_gradient, polyfit_hessian
from hnf_cli.training.finetune import FinetuneConfig
from hnf_cli.training.finetune_data import finetune_pool, level_set_points


def mean_angle(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean angle in degrees between the rows of two ``(N, 3)`` vector arrays."""
    return float(np.mean(angle_errors_deg(a.detach().double().numpy(), b.detach().double().numpy())))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pre", required=True, help="pre-trained checkpoint M")
    parser.add_argument("--tuned", required=True, help="fine-tuned checkpoint F")
    parser.add_argument("--sigma", type=float, default=FinetuneConfig().sigmas[0], help="targets' sigma")
    parser.add_argument("--k", type=int, default=FinetuneConfig().k, help="targets' samples per point")
    parser.add_argument("--pool-seed", type=int, default=FinetuneConfig().seed,
                        help="--seed of the fine-tuning run (rebuilds its pool)")
    parser.add_argument("--pool-size", type=int, default=FinetuneConfig().pool_size)
    parser.add_argument("--points", type=int, default=4096, help="points per measurement")
    parser.add_argument("--fresh-seed", type=int, default=12345, help="seed of the fresh level-set points")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)

    field_m = load_checkpoint(args.pre).field.eval().requires_grad_(False)
    field_f = load_checkpoint(args.tuned).field.eval()
    pool = finetune_pool(field_m, args.pool_size, args.pool_seed)
    fresh = level_set_points(field_m, args.points, pool.shape[1], args.fresh_seed, "cpu")
    sets = {"pool surface": pool[:args.points], "fresh surface": fresh}
    report: dict = {"pre": args.pre, "tuned": args.tuned, "sigma": args.sigma, "k": args.k}
    for name, points in sets.items():
        targets = polyfit_gradient(field_m, points, sigma=args.sigma, k=args.k, sampler="shared", seed=args.pool_seed)
        report[name] = {"tuned_vs_targets_deg": mean_angle(autodiff_gradient(field_f, points), targets),
                        "pre_vs_targets_deg": mean_angle(autodiff_gradient(field_m, points), targets)}
    with torch.no_grad():
        moved = field_f(fresh).reshape(-1).double()
    hessian = polyfit_hessian(field_m, fresh, sigma=2 * args.sigma, k=512, seed=args.fresh_seed).hessian
    offset = 0.5 * args.sigma ** 2 * hessian.diagonal(dim1=-2, dim2=-1).sum(-1).double()
    report["surface"] = {"tuned_on_pre_level_set_mean": float(moved.mean()),
                         "tuned_on_pre_level_set_mean_abs": float(moved.abs().mean()),
                         "smoothing_offset_mean": float(offset.mean()),
                         "smoothing_offset_mean_abs": float(offset.abs().mean()),
                         "correlation": float(np.corrcoef(moved.numpy(), offset.numpy())[0, 1])}
    if args.json:
        print(json.dumps(report))
        return 0
    for name in sets:
        r = report[name]
        print(f"{name}: F's AD vs targets {r['tuned_vs_targets_deg']:.2f} deg, M's {r['pre_vs_targets_deg']:.2f} deg")
    s = report["surface"]
    print(f"F on M's level set: mean {s['tuned_on_pre_level_set_mean']:.2e}, mean |F| "
          f"{s['tuned_on_pre_level_set_mean_abs']:.2e}; smoothing offset: mean {s['smoothing_offset_mean']:.2e}, "
          f"mean |.| {s['smoothing_offset_mean_abs']:.2e}; correlation {s['correlation']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
