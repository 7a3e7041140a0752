"""Operator accuracy on a trained field: normals and mean curvature against the mesh.

    python benchmarks/operator_accuracy.py [--checkpoint runs/bunny.ckpt] [--mesh ../shared/meshes/bunny.obj]
        [--points 8192] [--seed 0] [--threads N] [--out benchmarks/results/operator_accuracy]

Ground truth: ``cached_mesh_ground_truth(mesh, n_samples=--points, seed=--seed)``
(area-weighted vertex normals, cotangent mean curvature, interpolated at area-uniform
surface samples), moved to the field's normalised frame ``x_n = (x - center) * scale``.
Normals do not depend on the frame; the mean curvature is compared in the NORMALISED
frame (``H_n = H_mesh / scale``), so the RRE ``|k_hat - k| / max(|k|, 1)`` (its MEAN is
reported, not the RMS) depends on that frame choice. sigma and h are normalised-frame
lengths.

Normals (metrics L2, Ang in degrees, AA@1, AA@2), each method at the best setting of its
sweep by mean angle:

* AD;
* FD, h in {2/2^i : 5 <= i <= 9};
* GAD, k = 256 iid, sigma in {2e-3, 5e-3, 1e-2};
* SFD (one direction) and SFD_256 (256 directions), h in the FD set;
* polynomial fit, linear, k = 256 iid, sigma in {2e-3, 5e-3, 1e-2, 2e-2}; the sobol
  and shared samplers at the best sigma; the quadratic fit's gradient at the same
  sigmas.

Mean curvature (RRE): FD from the FD Hessian (h in the FD set) and the quadratic fit
(k = 256 iid, sigma in {5e-3, 7e-3, 1e-2, 2e-2}; k = 1024 iid and k = 256 sobol at the
best sigma).  One quadratic fit gives both the mean curvature and the gradient, so the
quadratic-gradient rows reuse the ``curvature(..., "polyfit")`` calls at the sigmas the
two sweeps share (same seed, same samples: the same fit ``gradient(..., degree=2)``
would compute; checked on a subset at start-up).

Every call goes through the library's chunked dispatchers (default memory budget).
Seconds are wall-clock seconds of each single call (2-core CPU, shared machine: compare
them as ratios; with other jobs on the machine use ``--threads 1``, which keeps them
steady). The runtime at 8192 points is about 6-8 minutes on this machine, so the sweeps
are the full ones asked for. Writes ``<out>.json`` and ``<out>.md`` and prints the
Markdown.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from hnf_cli.evaluation.ground_truth import cached_mesh_ground_truth
from hnf_cli.evaluation.metrics import curvature_metrics, normal_metrics
from hnf_cli.fields.checkpoint import load_checkpoint
from hnf_cli.operators import curvature, gradient

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import THREADS_HELP, write_report  # noqa: E402

FD_STEPS = [2.0 / 2**i for i in range(5, 10)]
GAD_SIGMAS = [2e-3, 5e-3, 1e-2]
LINEAR_SIGMAS = [2e-3, 5e-3, 1e-2, 2e-2]
CURVATURE_SIGMAS = [5e-3, 7e-3, 1e-2, 2e-2]


def h_label(h: float) -> str:
    """``2/2^i`` label of an FD step of the sweep."""
    return f"h = 2/{round(2.0 / h)}"


class Runner:
    """Runs operators on the GT points, scores and times them, keeps every result."""

    def __init__(self, field, points: torch.Tensor, gt_normals: np.ndarray, gt_mean: np.ndarray, seed: int):
        self.field, self.points, self.seed = field, points, seed
        self.gt_normals, self.gt_mean = gt_normals, gt_mean
        self.records: list[dict] = []

    def _record(self, group: str, method: str, param: str, value: float | None, seconds: float,
                grad: torch.Tensor | None, mean: torch.Tensor | None, **extra) -> dict:
        rec: dict = {"group": group, "method": method, "param": param, "value": value, "seconds": seconds, **extra}
        if grad is not None:
            rec["normals"] = normal_metrics(grad.detach().double().numpy(), self.gt_normals)
        if mean is not None:
            rec["curvature"] = curvature_metrics(mean.detach().double().numpy(), self.gt_mean)
        self.records.append(rec)
        ang = rec.get("normals", {}).get("ang_deg")
        rre = rec.get("curvature", {}).get("rre_mean")
        print(f"  {method:<28} {param:<16} Ang {ang if ang is None else f'{ang:.3f}'}"
              f"  RRE {rre if rre is None else f'{rre:.3f}'}  {seconds:.1f} s", flush=True)
        return rec

    def grad(self, group: str, method: str, param: str, value: float | None, op: str, **kw) -> dict:
        start = time.perf_counter()
        g = gradient(self.field, self.points, op, seed=self.seed, **kw)
        return self._record(group, method, param, value, time.perf_counter() - start, g, None, options=_opts(op, kw))

    def curv(self, group: str, method: str, param: str, value: float | None, op: str, **kw) -> dict:
        start = time.perf_counter()
        mean, g = curvature(self.field, self.points, "mean", op, seed=self.seed, **kw)
        return self._record(group, method, param, value, time.perf_counter() - start, g, mean,
                            options=_opts(op, kw))


def _opts(op: str, kw: dict) -> dict:
    return {"method": op, **{k: v for k, v in kw.items()}}


def best(records: list[dict], key: str) -> dict:
    """Record with the smallest normal Ang (``key="ang"``) or curvature RRE (``"rre"``)."""
    if key == "ang":
        return min(records, key=lambda r: r["normals"]["ang_deg"])
    return min(records, key=lambda r: r["curvature"]["rre_mean"])


def sigma_label(s: float) -> str:
    return f"sigma = {s:g}"


def run_all(args) -> dict:
    t_total = time.perf_counter()
    ckpt = load_checkpoint(args.checkpoint)
    field = ckpt.field.eval()
    field.requires_grad_(False)
    gt = cached_mesh_ground_truth(args.mesh, n_samples=args.points, seed=args.seed)
    center = np.asarray(ckpt.center, dtype=np.float64)
    pts = torch.from_numpy((gt["points"] - center) * ckpt.scale).to(torch.float32)
    gt_mean_n = gt["mean_curvature"] / ckpt.scale
    run = Runner(field, pts, gt["normals"], gt_mean_n, args.seed)
    print(f"{len(pts)} GT points of {args.mesh}; field {args.checkpoint} (scale {ckpt.scale:.4g})", flush=True)

    # the quadratic gradient of curvature() is the fit gradient(..., degree=2) computes
    sub = pts[:512]
    a = gradient(field, sub, "polyfit", sigma=1e-2, k=256, degree=2, seed=args.seed)
    _, b = curvature(field, sub, "mean", "polyfit", sigma=1e-2, k=256, seed=args.seed)
    reuse_diff = float((a - b).abs().max())
    assert reuse_diff < 1e-5 * float(a.abs().max()), f"quadratic gradients differ by {reuse_diff}"

    summary: list[dict] = []  # rows of the main table

    print("normals", flush=True)
    summary.append(run.grad("ad", "AD", "-", None, "ad"))
    fd = [run.grad("fd", "FD", h_label(h), h, "fd", h=h) for h in FD_STEPS]
    summary.append(best(fd, "ang"))
    gad = [run.grad("gad", "GAD k=256", sigma_label(s), s, "gad", sigma=s, k=256) for s in GAD_SIGMAS]
    summary.append(best(gad, "ang"))
    sfd = [run.grad("sfd", "SFD", h_label(h), h, "sfd", h=h, samples=1) for h in FD_STEPS]
    summary.append(best(sfd, "ang"))
    sfd256 = [run.grad("sfd256", "SFD_256", h_label(h), h, "sfd", h=h, samples=256) for h in FD_STEPS]
    summary.append(best(sfd256, "ang"))
    lin = [run.grad("poly1", "polyfit linear k=256 iid", sigma_label(s), s, "polyfit", sigma=s, k=256, degree=1)
           for s in LINEAR_SIGMAS]
    lin_best = best(lin, "ang")
    summary.append(lin_best)
    s_lin = lin_best["value"]
    for smp in ("sobol", "shared"):
        summary.append(run.grad(f"poly1_{smp}", f"polyfit linear k=256 {smp}", sigma_label(s_lin), s_lin,
                                "polyfit", sigma=s_lin, k=256, degree=1, sampler=smp))

    print("mean curvature (and the quadratic fit's gradient)", flush=True)
    fdc = [run.curv("fd_curv", "FD Hessian", h_label(h), h, "fd", h=h) for h in FD_STEPS]
    quad: dict[float, dict] = {}
    for s in sorted(set(LINEAR_SIGMAS) | set(CURVATURE_SIGMAS)):
        quad[s] = run.curv("poly2", "polyfit quadratic k=256 iid", sigma_label(s), s, "polyfit", sigma=s, k=256)
    quad_normals = [quad[s] for s in LINEAR_SIGMAS]
    quad_curv = [quad[s] for s in CURVATURE_SIGMAS]
    summary.append({**best(quad_normals, "ang"), "role": "normals"})
    fdc_best = best(fdc, "rre")
    summary.append({**fdc_best, "role": "curvature"})
    qc_best = best(quad_curv, "rre")
    summary.append({**qc_best, "role": "curvature"})
    s_q = qc_best["value"]
    summary.append({**run.curv("poly2_k1024", "polyfit quadratic k=1024 iid", sigma_label(s_q), s_q, "polyfit",
                               sigma=s_q, k=1024), "role": "curvature"})
    summary.append({**run.curv("poly2_sobol", "polyfit quadratic k=256 sobol", sigma_label(s_q), s_q, "polyfit",
                               sigma=s_q, k=256, sampler="sobol"), "role": "curvature"})

    meta = {
        "checkpoint": str(args.checkpoint), "checkpoint_sha256": ckpt.sha256, "mesh": str(args.mesh),
        "points": int(len(pts)), "seed": args.seed, "scale": ckpt.scale, "center": list(ckpt.center),
        "frame": "normalised (x_n = (x - center) * scale); mean curvature compared as H_mesh / scale",
        "rre": "mean of |k_hat - k| / max(|k|, 1) per point (normalised frame)",
        "torch": torch.__version__, "threads": torch.get_num_threads(),
        "machine": platform.processor() or platform.machine(), "date": time.strftime("%Y-%m-%d %H:%M"),
        "quadratic_gradient_reuse_max_diff": reuse_diff,
        "total_seconds": time.perf_counter() - t_total,
    }
    return {"meta": meta, "summary": summary, "records": run.records}


def _fmt(rec: dict, key: str, spec: str) -> str:
    section = "curvature" if key.startswith("rre") else "normals"
    value = rec.get(section, {}).get(key)
    return "-" if value is None else format(value, spec)


def markdown(result: dict) -> str:
    meta = result["meta"]
    head = ["| method | chosen parameter | L2 | Ang (deg) | AA@1 (%) | AA@2 (%) | RRE | seconds |",
            "|---|---|---|---|---|---|---|---|"]

    def row(rec: dict, label: str | None = None) -> str:
        return (f"| {label or rec['method']} | {rec['param']} | {_fmt(rec, 'l2', '.4f')}"
                f" | {_fmt(rec, 'ang_deg', '.3f')}"
                f" | {_fmt(rec, 'aa1', '.1f')} | {_fmt(rec, 'aa2', '.1f')} | {_fmt(rec, 'rre_mean', '.3f')}"
                f" | {rec['seconds']:.1f} |")

    lines = [f"Operator accuracy: {meta['checkpoint']} on {meta['points']} surface points of {meta['mesh']} "
             f"(seed {meta['seed']}), torch threads: {meta['threads']}, torch {meta['torch']} ({meta['date']}); "
             f"total {meta['total_seconds']:.0f} s.", "",
             "Best setting of each sweep (normals by Ang, curvature by RRE). RRE = mean per-point "
             "|k_hat - k| / max(|k|, 1) of the mean curvature in the normalised frame (H_mesh / scale, "
             f"scale {meta['scale']:.4g}). Curvature rows also score the gradient of the same stencil/fit.", ""]
    lines += head
    for rec in result["summary"]:
        label = rec["method"]
        if rec.get("role") == "normals":
            label += " (gradient)"
        elif rec.get("role") == "curvature":
            label += " (mean curvature)"
        lines.append(row(rec, label))
    lines += ["", "All settings:", ""] + head
    for rec in result["records"]:
        lines.append(row(rec))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("runs/bunny.ckpt"))
    parser.add_argument("--mesh", type=Path, default=Path("../shared/meshes/bunny.obj"))
    parser.add_argument("--points", type=int, default=8192)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/operator_accuracy"))
    parser.add_argument("--threads", type=int, default=None, help=THREADS_HELP)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    result = run_all(args)
    write_report(args.out, result, markdown(result))


if __name__ == "__main__":
    sys.exit(main())
