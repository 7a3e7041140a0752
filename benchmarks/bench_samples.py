"""Samples needed: normal accuracy of the polynomial fit against k, per sampler, on the bunny.

    python benchmarks/bench_samples.py [--checkpoint runs/bunny.ckpt] [--mesh ../shared/meshes/bunny.obj]
        [--points 8192] [--seeds 3] [--ks 16,32,64,128,256] [--threads N] [--quick]
        [--out benchmarks/results/samples]

For every k and sampler (iid, sobol, shared), ``polyfit_gradient(field, pts, sigma=1e-2,
k=k, sampler=s, seed=seed)`` (linear fit) on ``--points`` area-uniform surface points of
the mesh (``cached_mesh_ground_truth``, moved into the field's normalised frame), scored
by the mean angle to the mesh's ground-truth normals, averaged over ``--seeds`` seeds
(0, 1, ...). All samplers are averaged over the same seeds: iid draws new samples per
seed, sobol a new scrambling, shared a new stencil (one stencil for every query, so its
seed-to-seed spread is the largest; the per-seed values are kept).

Reference: iid at k = 256 (the authors' set-up), mean over the seeds. A (k, sampler)
qualifies when its mean error is within 3% of that reference; the report gives, per
sampler, the smallest qualifying k (target k <= 64: a 4x saving) and whether every larger
k qualifies too. Writes ``<out>.json``, ``<out>.md`` and ``<out>.png`` (error against k,
log2 axis, seed min-max bars, the 3% band above the reference). ``--quick``: 1024
points, 1 seed, k up to 64 plus 256 (a smoke run, not a measurement).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from hnf_cli.evaluation.evaluate import ground_truth_in_field
from hnf_cli.evaluation.ground_truth import cached_mesh_ground_truth
from hnf_cli.evaluation.metrics import normal_metrics
from hnf_cli.fields.checkpoint import load_checkpoint
from hnf_cli.operators.polyfit import polyfit_gradient

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import environment, write_report  # noqa: E402

SIGMA = 1e-2
SAMPLERS = ("iid", "sobol", "shared")
TOLERANCE = 1.03  # within 3% of the iid k = 256 mean angle error
REFERENCE_K = 256


def measure(field, pts: torch.Tensor, normals: np.ndarray, ks: list[int], seeds: list[int]) -> list[dict]:
    rows = []
    for k in ks:
        for sampler in SAMPLERS:
            angs, secs = [], []
            for seed in seeds:
                start = time.perf_counter()
                g = polyfit_gradient(field, pts, sigma=SIGMA, k=k, sampler=sampler, seed=seed)
                secs.append(time.perf_counter() - start)
                angs.append(normal_metrics(g.double().numpy(), normals)["ang_deg"])
            row = {"k": k, "sampler": sampler, "ang_deg": statistics.fmean(angs), "ang_deg_seeds": angs,
                   "ang_deg_min": min(angs), "ang_deg_max": max(angs), "seconds": statistics.median(secs)}
            rows.append(row)
            print(f"  k={k:<4} {sampler:<7} Ang {row['ang_deg']:.4f} deg (seeds {min(angs):.4f}..{max(angs):.4f})"
                  f"  {row['seconds']:.2f} s", flush=True)
    return rows


def analyse(rows: list[dict], tolerance: float = TOLERANCE) -> dict:
    """Reference error, per-row ratios and the smallest qualifying k per sampler."""
    ref = next(r for r in rows if r["k"] == REFERENCE_K and r["sampler"] == "iid")["ang_deg"]
    for r in rows:
        r["relative"] = r["ang_deg"] / ref
        r["qualifies"] = r["ang_deg"] <= tolerance * ref
    per_sampler = {}
    for s in SAMPLERS:
        mine = sorted((r for r in rows if r["sampler"] == s), key=lambda r: r["k"])
        ok = [r["k"] for r in mine if r["qualifies"]]
        k_min = min(ok) if ok else None
        stable = k_min is not None and all(r["qualifies"] for r in mine if r["k"] >= k_min)
        per_sampler[s] = {"k_min": k_min, "all_larger_qualify": stable,
                          "saving": (REFERENCE_K / k_min) if k_min else None}
    return {"reference_ang_deg": ref, "threshold_ang_deg": tolerance * ref, "tolerance": tolerance,
            "per_sampler": per_sampler}


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, a = result["rows"], result["analysis"]
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    ref, thr = a["reference_ang_deg"], a["threshold_ang_deg"]
    ks = sorted({r["k"] for r in rows})
    ax.axhspan(ref, thr, color="tab:green", alpha=0.15, label="within 3% of iid k=256")
    ax.axhline(ref, color="tab:green", lw=0.8)
    for s, marker in zip(SAMPLERS, "osD"):
        mine = sorted((r for r in rows if r["sampler"] == s), key=lambda r: r["k"])
        x = [r["k"] for r in mine]
        y = [r["ang_deg"] for r in mine]
        lo = [r["ang_deg"] - r["ang_deg_min"] for r in mine]
        hi = [r["ang_deg_max"] - r["ang_deg"] for r in mine]
        k_min = a["per_sampler"][s]["k_min"]
        ax.errorbar(x, y, yerr=[lo, hi], marker=marker, capsize=3,
                    label=f"{s} (smallest k within 3%: {k_min if k_min else 'none'})")
    ax.set_xscale("log", base=2)
    ax.set_xticks(ks, [str(k) for k in ks])
    ax.set_xlabel("samples per query k")
    ax.set_ylabel("mean angle error (deg)")
    meta = result["meta"]
    ax.set_title(f"Bunny normals, linear fit, sigma={SIGMA:g}, {meta['points']} points, {len(meta['seeds'])} seed(s)",
                 fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def markdown(result: dict) -> str:
    meta, a = result["meta"], result["analysis"]
    lines = [f"Samples needed: mean angle error of the linear fit (sigma = {SIGMA:g}) on {meta['points']} bunny "
             f"surface points, mean over seeds {meta['seeds']}, torch threads {meta['threads']} ({meta['date']})"
             f"{'; QUICK smoke run' if meta.get('quick') else ''}. Reference iid k = 256: "
             f"{a['reference_ang_deg']:.4f} deg; within 3%: <= {a['threshold_ang_deg']:.4f} deg. "
             f"Plot: `{meta['plot']}`.", "",
             "| k | sampler | Ang (deg) | seeds min..max | vs iid k=256 | within 3% | seconds |",
             "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lines.append(f"| {r['k']} | {r['sampler']} | {r['ang_deg']:.4f} | {r['ang_deg_min']:.4f}.."
                     f"{r['ang_deg_max']:.4f} | {r['relative']:.4f} | {'yes' if r['qualifies'] else 'no'} "
                     f"| {r['seconds']:.2f} |")
    lines += ["", "| sampler | smallest k within 3% | saving vs k = 256 | every larger k within 3% |",
              "|---|---|---|---|"]
    for s, v in a["per_sampler"].items():
        saving = f"{v['saving']:.0f}x" if v["saving"] else "-"
        lines.append(f"| {s} | {v['k_min'] if v['k_min'] else 'none'} | {saving} | "
                     f"{'yes' if v['all_larger_qualify'] else 'no'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("runs/bunny.ckpt"))
    parser.add_argument("--mesh", type=Path, default=Path("../shared/meshes/bunny.obj"))
    parser.add_argument("--points", type=int, default=8192)
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1, averaged for every sampler")
    parser.add_argument("--ks", default="16,32,64,128,256")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="smoke run: 1024 points, 1 seed, k in 16,32,64,256")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/samples"))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.quick:
        args.points, args.seeds, args.ks = min(args.points, 1024), 1, "16,32,64,256"
    ks = sorted({int(k) for k in args.ks.split(",")} | {REFERENCE_K})
    seeds = list(range(args.seeds))
    t0 = time.perf_counter()
    ckpt = load_checkpoint(args.checkpoint)
    field = ckpt.field.eval().requires_grad_(False)
    truth = ground_truth_in_field(ckpt, cached_mesh_ground_truth(args.mesh, n_samples=args.points, seed=0))
    print(f"{len(truth.points)} ground-truth points of {args.mesh}; field {args.checkpoint}", flush=True)
    rows = measure(field, truth.points, truth.normals, ks, seeds)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    png = args.out.with_suffix(".png")
    result = {"meta": {"checkpoint": str(args.checkpoint), "checkpoint_sha256": ckpt.sha256, "mesh": str(args.mesh),
                       "points": int(len(truth.points)), "seeds": seeds, "ks": ks, "sigma": SIGMA, "degree": 1,
                       "quick": bool(args.quick), "plot": str(png), **environment()},
              "rows": rows, "analysis": analyse(rows)}
    result["meta"]["total_seconds"] = time.perf_counter() - t0
    plot(result, png)
    write_report(args.out, result, markdown(result))


if __name__ == "__main__":
    sys.exit(main())
