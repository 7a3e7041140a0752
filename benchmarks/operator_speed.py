"""Operator speed: the cost of the polynomial fit, hnf vs the authors' set-up, memory.

    python benchmarks/operator_speed.py [--checkpoint runs/bunny.ckpt] [--mesh ../shared/meshes/bunny.obj]
        [--repeats 5] [--quick] [--parts a,b,c,d] [--threads N] [--out benchmarks/results/operator_speed]

(a) Overhead of the fit. For N = 4096 queries, k = 256, sigma = 1e-2 (normalised frame):
    ``polyfit_gradient(field, pts, sampler=s)`` for s in iid / sobol / shared against
    evaluating the field (no_grad) on N * k sample points generated beforehand, in the
    chunks ``polyfit_gradient`` itself uses. Ratio = fit time / evaluation time (target
    <= 1.15): what the sampling and the least squares add to the k field evaluations.
    Each fit is paired with its own evaluation run (order alternating) and the median of
    the per-pair ratios is reported. Because a shared CPU makes single timings swing, the
    fit's own work is also measured on its own: the same call on a free (linear) field
    gives the sampling + least-squares seconds, reported as 1 + those / evaluation time.
(b) hnf vs the authors' set-up. Reference: the straightforward
    ``benchmarks/reference_field.ReferenceField`` (same weights, checked equal) with iid
    Gaussian samples, k = 256, a least-squares fit per query. hnf: ``HybridField`` with the
    shared or Sobol sampler at the smallest k in {32, 64, 128} whose mean angle error on
    the bunny ground truth (4096 surface points, sigma = 1e-2) is within 3% of the iid
    k = 256 error. hnf's field with iid k = 256 is timed too, to split the speedup into
    "faster field" and "fewer samples". The three are run alternately, ``--repeats``
    rounds; medians are reported.
(c) Memory. Fresh subprocesses run ``hnf_cli.operators.gradient(field, pts, "polyfit",
    sigma=1e-2, k=256)`` for N = 2^14 and N = 2^18 uniform points (``--quick``: 2^16) and
    report their peak RSS during the operator (``VmHWM`` of /proc/self/status, reset once
    the field and points are loaded; ``ru_maxrss`` is not used because a forked child
    inherits the parent's size in it). Targets: below 2 GB at 2^18, not growing with N.
    The 2^18 run takes a few minutes on an idle 2-core CPU (23 min when it was shared).
(d) Mean curvature at the accuracy of the authors' set-up: as (b) with the quadratic fit,
    ``curvature(field, pts, "mean", "polyfit", sigma=1e-2, k, sampler)``, scored by the
    mean RRE against the mesh's cotangent mean curvature (normalised frame). Reference:
    ``ReferenceField`` with iid k = 256; hnf: the shared or Sobol sampler at the smallest
    k in {32, 64, 128} whose RRE is within 3% of hnf's iid k = 256; hnf iid k = 256 timed
    too (faster field x fewer samples). Needs the bunny checkpoint and mesh.

The field is the bunny checkpoint when it exists (needed for (b)); otherwise (a) and (c)
use a fresh default NGP field with tables uniform in +-1e-2. ``--parts`` reruns some
parts and carries the others over (with their date) from an existing ``<out>.json``.
Writes ``<out>.json`` and ``<out>.md`` and prints the Markdown. Times are wall-clock on a
shared machine: read the ratios (measured in the same process, interleaved), not the
absolute seconds.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import THREADS_HELP, write_report  # noqa: E402
from reference_field import ReferenceField  # noqa: E402

from hnf_cli.evaluation.ground_truth import cached_mesh_ground_truth  # noqa: E402
from hnf_cli.evaluation.metrics import curvature_metrics, normal_metrics  # noqa: E402
from hnf_cli.fields.checkpoint import load_checkpoint  # noqa: E402
from hnf_cli.fields.compiled import compile_field  # noqa: E402
from hnf_cli.fields.config import FieldConfig  # noqa: E402
from hnf_cli.fields.field import HybridField  # noqa: E402
from hnf_cli.operators import curvature  # noqa: E402
from hnf_cli.operators.engine import chunk_size  # noqa: E402
from hnf_cli.operators.polyfit import n_coefficients, polyfit_gradient  # noqa: E402
from hnf_cli.operators.sampling import block_queries, make_sampler  # noqa: E402

SIGMA = 1e-2
K_CANDIDATES = (32, 64, 128)
FAST_SAMPLERS = ("shared", "sobol")
TOLERANCE = 1.03  # "within 3%" of the iid k=256 mean angle error
ALL_PARTS = ("a", "b", "c", "d")


def _timed(fn) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def make_field(checkpoint: Path | None) -> tuple[HybridField, str, object]:
    """The bunny checkpoint's field if present, else a fresh NGP field with random tables."""
    if checkpoint is not None and checkpoint.is_file():
        ckpt = load_checkpoint(checkpoint)
        field = ckpt.field
        source = str(checkpoint)
    else:
        ckpt = None
        torch.manual_seed(0)
        field = HybridField(FieldConfig.preset("ngp"))
        with torch.no_grad():
            for p in field.encoding.parameters():
                p.uniform_(-1e-2, 1e-2)
        source = "fresh ngp field, tables uniform in +-1e-2"
    field.eval().requires_grad_(False)
    return field, source, ckpt


def gt_points(ckpt, mesh: Path, n: int, seed: int) -> tuple[torch.Tensor, np.ndarray]:
    gt = cached_mesh_ground_truth(mesh, n_samples=n, seed=seed)
    pts = (gt["points"] - np.asarray(ckpt.center, dtype=np.float64)) * ckpt.scale
    return torch.from_numpy(pts).to(torch.float32), gt["normals"]


# --------------------------------------------------------------------------- (a)


def _free_field(x: torch.Tensor) -> torch.Tensor:
    """A field that costs (almost) nothing: isolates the sampling and fitting work."""
    return x[:, 0] + 0.5 * x[:, 1] - x[:, 2]


def fit_overhead(field, pts: torch.Tensor, k: int, repeats: int, seed: int) -> dict:
    n, m = pts.shape
    size = chunk_size(n, m, samples_per_point=k, bytes_per_sample=4096 + 8 * (n_coefficients(m, 1) + 2 * m),
                      align=block_queries(k))
    z = make_sampler("iid", k, m, seed=seed)(0, n)
    x = (pts.double().unsqueeze(1) + SIGMA * z).to(pts.dtype).reshape(n * k, m).contiguous()

    def evaluate() -> None:
        with torch.no_grad():
            for a in range(0, n, size):
                field(x[a * k : min(a + size, n) * k])

    samplers = ("iid", "sobol", "shared")
    fits = {s: (lambda s=s: polyfit_gradient(field, pts, sigma=SIGMA, k=k, sampler=s, seed=seed)) for s in samplers}
    free = {s: (lambda s=s: polyfit_gradient(_free_field, pts, sigma=SIGMA, k=k, sampler=s, seed=seed))
            for s in samplers}
    evaluate()
    for fn in (*fits.values(), *free.values()):
        fn()  # warm-up (and the Sobol engine's first use)
    t_eval: list[float] = []
    t_fit: dict[str, list[float]] = {s: [] for s in fits}
    t_free: dict[str, list[float]] = {s: [] for s in fits}
    pair_ratio: dict[str, list[float]] = {s: [] for s in fits}
    for r in range(repeats):
        for s, fn in fits.items():  # each fit next to its own evaluation run, order alternating
            if r % 2 == 0:
                te, tf = _timed(evaluate)[0], _timed(fn)[0]
            else:
                tf, te = _timed(fn)[0], _timed(evaluate)[0]
            t_eval.append(te)
            t_fit[s].append(tf)
            pair_ratio[s].append(tf / te)
            t_free[s].append(min(_timed(free[s])[0] for _ in range(2)))
    e = statistics.median(t_eval)
    e_min = min(t_eval)
    rows = []
    for s, ts in t_fit.items():
        overhead = statistics.median(t_free[s])
        rows.append({"sampler": s, "fit_seconds": statistics.median(ts), "eval_seconds": e,
                     "ratio": statistics.median(pair_ratio[s]), "ratio_of_medians": statistics.median(ts) / e,
                     "overhead_seconds": overhead, "ratio_from_overhead": 1.0 + overhead / e_min,
                     "fit_runs": ts, "pair_ratios": pair_ratio[s], "free_field_runs": t_free[s]})
    return {"queries": n, "k": k, "sigma": SIGMA, "chunk_queries": size, "evaluations": n * k,
            "eval_runs": t_eval, "eval_seconds_min": e_min, "eval_per_s": n * k / e, "rows": rows}


# --------------------------------------------------------------------------- (b)


def _race_at_reference_accuracy(field: HybridField, ref: ReferenceField, op, error, metric: str,
                                repeats: int) -> dict:
    """Shared body of (b) and (d).

    ``op(f, k, sampler)`` runs the operator on field ``f``; ``error(out)`` scores its
    output (lower is better) under the name ``metric``. Picks the smallest k in
    :data:`K_CANDIDATES` (best fast sampler at that k) whose error is within
    :data:`TOLERANCE` of hnf's iid k = 256, then times the reference field with iid
    k = 256, hnf with iid k = 256 and hnf at the chosen k, alternately, ``repeats``
    rounds. ``ref`` is the reference field with ``field``'s weights.
    """
    t, out = _timed(lambda: op(field, 256, "iid"))
    base = error(out)
    trials = []
    for k in K_CANDIDATES:
        for s in FAST_SAMPLERS:
            tk, out_k = _timed(lambda k=k, s=s: op(field, k, s))
            e = error(out_k)
            trials.append({"k": k, "sampler": s, metric: e, "relative": e / base, "seconds": tk,
                           "qualifies": e <= TOLERANCE * base})
    ok = [r for r in trials if r["qualifies"]]
    if ok:
        k_min = min(r["k"] for r in ok)
        choice = min((r for r in ok if r["k"] == k_min), key=lambda r: r[metric])
    else:  # the claim fails: fall back to k = 256 with the shared sampler
        choice = {"k": 256, "sampler": "shared"}
    k_c, s_c = choice["k"], choice["sampler"]
    compiled = compile_field(field)
    compile_seconds = _timed(lambda: op(compiled, k_c, s_c))[0]  # one-off: compilation + one run
    runs = {
        "reference iid k=256": lambda: op(ref, 256, "iid"),
        "hnf iid k=256": lambda: op(field, 256, "iid"),
        f"hnf {s_c} k={k_c}": lambda: op(field, k_c, s_c),
        f"hnf --compile {s_c} k={k_c}": lambda: op(compiled, k_c, s_c),
    }
    times: dict[str, list[float]] = {name: [] for name in runs}
    outputs: dict[str, torch.Tensor] = {}
    for _ in range(repeats):
        for name, fn in runs.items():
            dt, out = _timed(fn)
            times[name].append(dt)
            outputs[name] = out
    med = {name: statistics.median(ts) for name, ts in times.items()}
    ref_name, hnf_iid, hnf_fast, hnf_compiled = list(runs)
    rounds = [r / f for r, f in zip(times[ref_name], times[hnf_fast])]
    return {
        "sigma": SIGMA, f"iid256_{metric}": base, "iid256_seconds_first": t,
        f"reference_{metric}": error(outputs[ref_name]), "trials": trials, "tolerance": TOLERANCE,
        "chosen": {"k": k_c, "sampler": s_c}, f"chosen_{metric}": error(outputs[hnf_fast]),
        "claim_holds_accuracy": bool(ok), "times": times, "median_seconds": med,
        "speedup": med[ref_name] / med[hnf_fast], "speedup_median_of_rounds": statistics.median(rounds),
        "field_speedup": med[ref_name] / med[hnf_iid], "sample_speedup": med[hnf_iid] / med[hnf_fast],
        f"compiled_{metric}": error(outputs[hnf_compiled]), "compile_seconds": compile_seconds,
        "compiled_speedup": med[ref_name] / med[hnf_compiled],
        "compiled_speedup_median_of_rounds": statistics.median(
            [r / c for r, c in zip(times[ref_name], times[hnf_compiled])]),
        "compile_gain": med[hnf_fast] / med[hnf_compiled],
        "compiled_fallback": compiled.fallback_reason,
        "names": {"reference": ref_name, "hnf_iid": hnf_iid, "hnf_fast": hnf_fast, "hnf_compiled": hnf_compiled},
    }


def _reference(field: HybridField) -> ReferenceField:
    """The straightforward reference field with ``field``'s weights, frozen."""
    return ReferenceField(field.config).load_from(field).eval().requires_grad_(False)


def versus_reference(field: HybridField, pts: torch.Tensor, normals: np.ndarray, repeats: int, seed: int) -> dict:
    """(b): normals by the linear fit, hnf vs the authors' set-up at its mean angle."""
    ref = _reference(field)
    n_probe = min(2048, len(pts))
    with torch.no_grad():
        probe = pts[:n_probe] + 0.01 * torch.randn(n_probe, 3, generator=torch.Generator().manual_seed(1))
        diff = float((field(probe) - ref(probe)).abs().max())
    assert diff < 1e-5, f"reference and hnf fields disagree by {diff}"

    def normals_by(f, k: int, s: str) -> torch.Tensor:
        return polyfit_gradient(f, pts, sigma=SIGMA, k=k, sampler=s, seed=seed)

    def ang(g: torch.Tensor) -> float:
        return normal_metrics(g.double().numpy(), normals)["ang_deg"]

    return {"queries": len(pts), "max_field_difference": diff,
            **_race_at_reference_accuracy(field, ref, normals_by, ang, "ang_deg", repeats)}


# --------------------------------------------------------------------------- (d)


def gt_mean_curvature(ckpt, mesh: Path, n: int, seed: int) -> np.ndarray:
    """Ground-truth mean curvature at the points of :func:`gt_points`, normalised frame."""
    return cached_mesh_ground_truth(mesh, n_samples=n, seed=seed)["mean_curvature"] / ckpt.scale


def curvature_versus_reference(field: HybridField, pts: torch.Tensor, gt_mean: np.ndarray, repeats: int,
                               seed: int) -> dict:
    """(d): mean curvature by the quadratic fit, hnf vs the authors' set-up at its RRE."""

    def mean_h(f, k: int, s: str) -> torch.Tensor:
        return curvature(f, pts, "mean", "polyfit", sigma=SIGMA, k=k, sampler=s, seed=seed)[0]

    def rre(v: torch.Tensor) -> float:
        return curvature_metrics(v.double().numpy(), gt_mean)["rre_mean"]

    race = _race_at_reference_accuracy(field, _reference(field), mean_h, rre, "rre_mean", repeats)
    return {"queries": len(pts), "degree": 2, **race}


# --------------------------------------------------------------------------- (c)

_MEMORY_SCRIPT = textwrap.dedent(
    """
    import json, sys, time
    import torch
    sys.path.insert(0, {bench!r})
    from operator_speed import make_field
    from pathlib import Path
    from common import proc_status as status, reset_peak_rss
    from hnf_cli.operators import gradient

    field, source, _ = make_field(Path({ckpt!r}) if {ckpt!r} else None)
    g = torch.Generator().manual_seed(0)
    pts = torch.rand({n}, 3, generator=g) * 1.8 - 0.9
    load_peak, before = status("VmHWM"), status("VmRSS")
    reset = reset_peak_rss()  # reset the high-water mark, so VmHWM below is the operator's peak alone
    start = time.perf_counter()
    out = gradient(field, pts, "polyfit", sigma={sigma}, k={k})
    seconds = time.perf_counter() - start
    peak = status("VmHWM")
    assert out.shape == ({n}, 3) and bool(torch.isfinite(out).all())
    print("RESULT " + json.dumps({{"n": {n}, "k": {k}, "peak_kb": peak, "before_kb": before, "load_peak_kb": load_peak,
                                  "hwm_reset": reset, "seconds": seconds, "source": source}}))
    """
)


def memory_run(checkpoint: Path | None, n: int, k: int) -> dict:
    """Peak RSS of one operator run in a fresh interpreter.

    Read from ``/proc/self/status`` (``VmHWM``, reset through ``clear_refs`` once the field
    and points are loaded) rather than ``ru_maxrss``, which a forked child inherits from
    its parent's size at the fork.
    """
    ckpt = str(checkpoint) if checkpoint is not None and checkpoint.is_file() else ""
    code = _MEMORY_SCRIPT.format(bench=str(Path(__file__).resolve().parent), ckpt=ckpt, n=n, k=k, sigma=SIGMA)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"memory run N={n} failed:\n{proc.stderr[-2000:]}")
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    res = json.loads(line[len("RESULT ") :])
    for key in ("peak", "before", "load_peak"):
        res[f"{key}_mb"] = res[f"{key}_kb"] / 1024
    res["operator_mb"] = res["peak_mb"] - res["before_mb"]
    res["process_peak_mb"] = max(res["peak_mb"], res["load_peak_mb"])
    return res


# --------------------------------------------------------------------------- report


def _carried(part: dict) -> str:
    threads = f", {part['threads']} threads" if "threads" in part else ""
    return f" (carried over from the run of {part['date']}{threads})" if part.get("carried_over") else ""


def _compiled_lines(part: dict) -> list[str]:
    if "compiled_speedup" not in part:
        return []
    n = part["names"]
    fallback = f" (torch.compile FAILED: {part['compiled_fallback']})" if part.get("compiled_fallback") else ""
    return ["", f"With `--compile`{fallback}: {n['reference']} -> {n['hnf_compiled']}: "
            f"**{part['compiled_speedup']:.2f}x** (median of per-round ratios "
            f"{part['compiled_speedup_median_of_rounds']:.2f}x; compiling gains {part['compile_gain']:.2f}x over "
            f"the same run without it), after a one-off {part['compile_seconds']:.1f} s for compilation and the "
            "first run (not in the timings)."]


def _versus_markdown(part: dict, heading: str, metric: str, column: str, fmt: str) -> list[str]:
    """Lines of part (b) or (d): the k trials, the timed set-ups and the speedups."""
    n = part["names"]
    lines = ["", heading, "", f"| k | sampler | {column} | vs iid k=256 | within 3% |", "|---|---|---|---|---|",
             f"| 256 | iid | {part[f'iid256_{metric}']:{fmt}} | 1.000 | - |"]
    for r in part["trials"]:
        lines.append(f"| {r['k']} | {r['sampler']} | {r[metric]:{fmt}} | {r['relative']:.4f} | "
                     f"{'yes' if r['qualifies'] else 'no'} |")
    lines += ["", f"| set-up | {column} | median time (s) | runs (s) |", "|---|---|---|---|"]
    errors = {n["reference"]: part[f"reference_{metric}"], n["hnf_iid"]: part[f"iid256_{metric}"],
              n["hnf_fast"]: part[f"chosen_{metric}"], n.get("hnf_compiled"): part.get(f"compiled_{metric}")}
    for name, ts in part["times"].items():
        lines.append(f"| {name} | {errors[name]:{fmt}} | {part['median_seconds'][name]:.2f} | "
                     f"{', '.join(f'{t:.2f}' for t in ts)} |")
    lines += ["", f"Speedup {n['reference']} -> {n['hnf_fast']}: **{part['speedup']:.2f}x** (ratio of medians; "
              f"median of per-round ratios {part['speedup_median_of_rounds']:.2f}x) = faster field "
              f"{part['field_speedup']:.2f}x x fewer samples {part['sample_speedup']:.2f}x. "
              f"Target >= 5x. Accuracy criterion met: {'yes' if part['claim_holds_accuracy'] else 'NO'}.",
              *_compiled_lines(part)]
    return lines


def markdown(result: dict) -> str:
    meta = result["meta"]
    lines = [f"Operator speed, torch threads: {meta['threads']}, torch {meta['torch']} ({meta['date']}); "
             f"field: {meta['field']}; this run {meta['total_seconds']:.0f} s (parts {meta['parts']}). "
             "Shared 2-core machine: read the ratios, measured interleaved in one process.", ""]
    a = result.get("fit_overhead")
    if a is not None:
        lines += [f"(a) Polynomial fit vs its k field evaluations{_carried(a)}: N = {a['queries']}, k = {a['k']}, "
                  f"sigma = {a['sigma']:g}, chunks of {a['chunk_queries']} queries; evaluating the "
                  f"{a['evaluations']} sample points alone (no_grad): median {a['rows'][0]['eval_seconds']:.2f} s, "
                  f"fastest {a['eval_seconds_min']:.2f} s. 'ratio' = median over rounds of fit / adjacent evaluation "
                  "run; 'fit work' = the same fit on a free (linear) field, i.e. sampling + least squares, "
                  "and 1 + fit work / fastest evaluation. Target ratio <= 1.15.", "",
                  "| sampler | fit (s) | evaluations only (s) | ratio | fit work (s) | 1 + fit work / evaluations |",
                  "|---|---|---|---|---|---|"]
        for r in a["rows"]:
            lines.append(f"| {r['sampler']} | {r['fit_seconds']:.2f} | {r['eval_seconds']:.2f} | {r['ratio']:.3f} "
                         f"| {r['overhead_seconds']:.3f} | {r['ratio_from_overhead']:.3f} |")
    b = result.get("versus_reference")
    if b is not None:
        lines += _versus_markdown(
            b, f"(b) Normals at the accuracy of the authors' set-up{_carried(b)}: {b['queries']} bunny surface "
            f"points, sigma = {b['sigma']:g}, linear fit. Accuracy criterion: mean angle within 3% of iid "
            f"k = 256 ({b['iid256_ang_deg']:.3f} deg; <= {b['tolerance'] * b['iid256_ang_deg']:.3f} deg).",
            "ang_deg", "Ang (deg)", ".3f")
    d = result.get("curvature_versus_reference")
    if d is not None:
        lines += _versus_markdown(
            d, f"(d) Mean curvature at the accuracy of the authors' set-up{_carried(d)}: {d['queries']} bunny "
            f"surface points, sigma = {d['sigma']:g}, quadratic fit, mean RRE against the cotangent mean "
            f"curvature (normalised frame). Criterion: RRE within 3% of iid k = 256 "
            f"({d['iid256_rre_mean']:.4f}; <= {d['tolerance'] * d['iid256_rre_mean']:.4f}).",
            "rre_mean", "RRE", ".4f")
    c = result.get("memory")
    if c:
        rows = c["runs"]
        lines += ["", f"(c) Peak RSS of `gradient(field, pts, \"polyfit\", sigma=1e-2, k=256)` in fresh subprocesses"
                  f"{_carried(c)} (torch's default threads; uniform points in [-0.9, 0.9]^3; VmHWM reset after "
                  "loading the field and points, "
                  "so 'peak during operator' is the operator's own high-water mark, field included). "
                  "Target: < 2 GB at 2^18, not growing with N.", "",
                  "| N | k | RSS before (MB) | peak during operator (MB) | operator adds (MB) "
                  "| peak while loading (MB) | seconds |", "|---|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| 2^{int(np.log2(r['n']))} | {r['k']} | {r['before_mb']:.0f} | {r['peak_mb']:.0f} | "
                         f"{r['operator_mb']:.0f} | {r['load_peak_mb']:.0f} | {r['seconds']:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("runs/bunny.ckpt"))
    parser.add_argument("--mesh", type=Path, default=Path("../shared/meshes/bunny.obj"))
    parser.add_argument("--queries", type=int, default=4096, help="N for (a) and (b)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="memory run at 2^16 instead of 2^18")
    parser.add_argument("--parts", default="a,b,c,d",
                        help="parts to run (a,b,c,d); the others are carried over from an existing <out>.json")
    parser.add_argument("--skip-memory", action="store_true", help="same as leaving c out of --parts")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/operator_speed"))
    parser.add_argument("--threads", type=int, default=None, help=THREADS_HELP)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    parts = {p.strip() for p in args.parts.split(",") if p.strip()}
    if args.skip_memory:
        parts.discard("c")
    t0 = time.perf_counter()
    date = time.strftime("%Y-%m-%d %H:%M")
    field, source, ckpt = make_field(args.checkpoint)
    if ckpt is not None and args.mesh.is_file():
        pts, normals = gt_points(ckpt, args.mesh, args.queries, args.seed)
        gt_mean = gt_mean_curvature(ckpt, args.mesh, args.queries, args.seed)
    else:
        pts = torch.rand(args.queries, 3, generator=torch.Generator().manual_seed(args.seed)) * 1.6 - 0.8
        normals = gt_mean = None
    print(f"field: {source}", flush=True)
    previous: dict = {}
    json_path = args.out.with_suffix(".json")
    if parts != set(ALL_PARTS) and json_path.is_file():
        previous = json.loads(json_path.read_text())
    result: dict = {}
    if "a" in parts:
        print("(a) fit overhead", flush=True)
        result["fit_overhead"] = {**fit_overhead(field, pts, 256, args.repeats, args.seed), "date": date,
                                  "threads": torch.get_num_threads()}
    if "b" in parts:
        if normals is not None:
            print("(b) hnf vs reference", flush=True)
            result["versus_reference"] = {**versus_reference(field, pts, normals, args.repeats, args.seed),
                                          "date": date, "threads": torch.get_num_threads()}
        else:
            print("(b) skipped: needs the bunny checkpoint and mesh", flush=True)
    if "d" in parts:
        if gt_mean is not None:
            print("(d) curvature, hnf vs reference", flush=True)
            result["curvature_versus_reference"] = {
                **curvature_versus_reference(field, pts, gt_mean, args.repeats, args.seed), "date": date,
                "threads": torch.get_num_threads()}
        else:
            print("(d) skipped: needs the bunny checkpoint and mesh", flush=True)
    if "c" in parts:
        runs = []
        for n in (2**14, 2**16 if args.quick else 2**18):
            print(f"(c) memory, N = {n}", flush=True)
            runs.append(memory_run(args.checkpoint, n, 256))
        result["memory"] = {"runs": runs, "date": date}
    for key in ("fit_overhead", "versus_reference", "memory", "curvature_versus_reference"):
        old = previous.get(key)
        if key not in result and isinstance(old, dict) and "date" in old:
            result[key] = {**old, "carried_over": True}
    result["meta"] = {"field": source, "torch": torch.__version__, "threads": torch.get_num_threads(),
                      "machine": platform.processor() or platform.machine(), "date": date,
                      "parts": ",".join(sorted(parts)), "total_seconds": time.perf_counter() - t0,
                      "quick": bool(args.quick)}
    write_report(args.out, result, markdown(result))


if __name__ == "__main__":
    main()
