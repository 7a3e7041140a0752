"""Memory: peak RSS of a chunked operator at 2^14 and 2^22 queries, against the --max-memory budget.

    python benchmarks/bench_memory.py [--checkpoint runs/bunny.ckpt] [--sizes 14,22] [--max-memory 512]
        [--operator shared16|fd] [--extra-budgets 128] [--quick] [--out benchmarks/results/memory]

Each run is a fresh interpreter that loads the field (the bunny checkpoint if present,
else a fresh default NGP field), draws N uniform points in [-0.9, 0.9]^3 (float32), then
reads ``VmRSS`` ("baseline": torch, field and points loaded), resets the high-water mark
(``/proc/self/clear_refs``) and runs the operator through the library's chunked engine
with ``max_memory_mb`` = the budget (what ``hnf normals --max-memory`` passes on). The
operator is cheap so that 2^22 queries finish in minutes: ``shared16`` =
``gradient(field, pts, "polyfit", sigma=1e-2, k=16, sampler="shared")`` (one matrix
product per chunk), or ``fd`` (central differences, h = 2/128).

What the budget bounds. ``hnf_cli.operators.engine.chunk_size`` turns the budget into a
number of queries per chunk from an assumed cost per field sample (4 KiB + the fit's
own arrays); only that per-chunk working memory is budgeted. The inputs (N x 3 float32)
and the outputs (the gradients, N x 3 float32, allocated once for all N by
``run_chunked``) are the job's data, 12 bytes per query each: 48 MiB each at 2^22.
Reported per run:

* ``peak`` = VmHWM during the operator (whole process: interpreter, torch, field, points);
* ``operator adds`` = peak - baseline;
* ``working`` = peak - baseline - output bytes: the chunk's working memory, compared with
  the budget (target: below it);
* ``peak - I/O`` = peak - input bytes - output bytes: the part that must not grow with N.

Target "same within 20% for 2^14 and 2^22": the ratio of the whole-process peaks, and
the same ratio with the N-proportional input and output arrays taken out. ``--quick``:
2^12 and 2^14 with budgets of 64 and 16 MB (a smoke run). Writes ``<out>.json`` and ``<out>.md``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_report  # noqa: E402

MIB = 2**20
SIGMA = 1e-2
H = 2 / 128
OPERATORS = {
    "shared16": ('"polyfit"', "sigma=1e-2, k=16, sampler='shared'", "polyfit shared k=16, sigma=1e-2"),
    "fd": ('"fd"', f"h={H!r}", "central differences h=2/128"),
}

_SCRIPT = textwrap.dedent(
    """
    import json, sys, time
    import torch
    sys.path.insert(0, {bench!r})
    from pathlib import Path
    from operator_speed import make_field
    from common import proc_status as status, reset_peak_rss
    from hnf_cli.operators import gradient

    field, source, _ = make_field(Path({ckpt!r}) if {ckpt!r} else None)
    pts = torch.rand({n}, 3, generator=torch.Generator().manual_seed(0)) * 1.8 - 0.9
    gradient(field, pts[:64], {method}, {kwargs}, max_memory_mb={budget})  # warm-up: lazy allocations, stencils
    load_peak, before = status("VmHWM"), status("VmRSS")
    reset = reset_peak_rss()  # VmHWM below: the operator's peak (the whole process's RSS)
    start = time.perf_counter()
    out = gradient(field, pts, {method}, {kwargs}, max_memory_mb={budget})
    seconds = time.perf_counter() - start
    peak = status("VmHWM")
    assert out.shape == ({n}, 3) and bool(torch.isfinite(out).all())
    print("RESULT " + json.dumps({{"peak_kb": peak, "before_kb": before, "load_peak_kb": load_peak, "hwm_reset": reset,
                                  "seconds": seconds, "source": source, "threads": torch.get_num_threads(),
                                  "input_bytes": pts.numel() * pts.element_size(),
                                  "output_bytes": out.numel() * out.element_size()}}))
    """
)


def chunk_queries(operator: str, n: int, budget: float) -> int:
    """Queries per chunk the engine picks for this operator and budget (same formula as the library)."""
    from hnf_cli.operators.engine import chunk_size
    from hnf_cli.operators.polyfit import n_coefficients
    from hnf_cli.operators.sampling import block_queries

    if operator == "shared16":
        return chunk_size(n, 3, max_memory_mb=budget, samples_per_point=16,
                          bytes_per_sample=4096 + 8 * (n_coefficients(3, 1) + 6), align=block_queries(16))
    return chunk_size(n, 3, max_memory_mb=budget, samples_per_point=6)


def memory_run(checkpoint: Path | None, operator: str, n: int, budget: float) -> dict:
    method, kwargs, _ = OPERATORS[operator]
    ckpt = str(checkpoint) if checkpoint is not None and checkpoint.is_file() else ""
    code = _SCRIPT.format(bench=str(Path(__file__).resolve().parent), ckpt=ckpt, n=n, method=method,
                          kwargs=kwargs, budget=budget)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"memory run N={n} failed:\n{proc.stderr[-2000:]}")
    res = json.loads(next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))[len("RESULT "):])
    peak, before = res["peak_kb"] / 1024, res["before_kb"] / 1024
    inp, outp = res["input_bytes"] / MIB, res["output_bytes"] / MIB
    res.update({"n": n, "operator": operator, "budget_mb": budget, "chunk_queries": chunk_queries(operator, n, budget),
                "peak_mb": peak, "before_mb": before, "load_peak_mb": res["load_peak_kb"] / 1024,
                "input_mb": inp, "output_mb": outp, "operator_mb": peak - before,
                "working_mb": peak - before - outp, "peak_minus_io_mb": peak - inp - outp})
    res["under_budget"] = res["working_mb"] <= budget
    return res


def analyse(runs: list[dict], budget: float, tolerance: float = 1.2) -> dict:
    main = sorted((r for r in runs if r["budget_mb"] == budget), key=lambda r: r["n"])
    small, large = main[0], main[-1]
    ratio = large["peak_mb"] / small["peak_mb"]
    ratio_io = large["peak_minus_io_mb"] / small["peak_minus_io_mb"]
    return {"small_n": small["n"], "large_n": large["n"], "budget_mb": budget,
            "peak_ratio": ratio, "peak_ratio_without_io": ratio_io, "tolerance": tolerance,
            "same_within_tolerance": ratio <= tolerance, "same_within_tolerance_without_io": ratio_io <= tolerance,
            "all_under_budget": all(r["under_budget"] for r in runs),
            "max_working_over_budget": max(r["working_mb"] / r["budget_mb"] for r in runs)}


def markdown(result: dict) -> str:
    meta, a = result["meta"], result["analysis"]
    quick = "; QUICK smoke run" if meta.get("quick") else ""
    lines = [f"Memory: peak RSS (VmHWM, whole process) of `{meta['operator_label']}` through the chunked engine, fresh "
             f"subprocesses ({meta['date']}, field: {meta['field']}){quick}. "
             "'working' = peak - baseline - the output array: the per-chunk memory that `--max-memory` bounds; "
             "'peak - I/O' takes the N-proportional input points and output gradients (12 bytes per query each) "
             "out of the peak.", "",
             "| N | budget (MB) | chunk (queries) | baseline (MB) | peak (MB) | operator adds (MB) | output (MB) "
             "| working (MB) | under budget | peak - I/O (MB) | seconds |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in result["runs"]:
        lines.append(f"| 2^{r['n'].bit_length() - 1} | {r['budget_mb']:g} | {r['chunk_queries']} "
                     f"| {r['before_mb']:.0f} | {r['peak_mb']:.0f} | {r['operator_mb']:.0f} | {r['output_mb']:.0f} "
                     f"| {r['working_mb']:.0f} "
                     f"| {'yes' if r['under_budget'] else 'NO'} | {r['peak_minus_io_mb']:.0f} | {r['seconds']:.1f} |")
    lines += ["", f"Peak at 2^{a['large_n'].bit_length() - 1} / peak at 2^{a['small_n'].bit_length() - 1} "
              f"(budget {a['budget_mb']:g} MB): **{a['peak_ratio']:.3f}** whole process, "
              f"{a['peak_ratio_without_io']:.3f} without the input and output arrays (target <= {a['tolerance']:.2f})."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("runs/bunny.ckpt"))
    parser.add_argument("--sizes", default="14,22", help="log2 of the query counts")
    parser.add_argument("--max-memory", type=float, default=512.0, help="budget in MB (the engine's default)")
    parser.add_argument("--extra-budgets", default="128",
                        help="further budgets run at the smallest size only (empty for none)")
    parser.add_argument("--operator", choices=sorted(OPERATORS), default="shared16")
    parser.add_argument("--quick", action="store_true", help="smoke run: 2^12 and 2^14, budgets 64 and 16 MB")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/memory"))
    args = parser.parse_args(argv)
    sizes = sorted(int(s) for s in args.sizes.split(","))
    extra = [float(b) for b in args.extra_budgets.split(",") if b.strip()]
    if args.quick:  # small sizes, and a small budget so that both still run in several chunks
        sizes, args.max_memory, extra = [12, 14], 64.0, [16.0]
    t0 = time.perf_counter()
    plan = [(2**s, args.max_memory) for s in sizes] + [(2**sizes[0], b) for b in extra if b != args.max_memory]
    runs = []
    for n, budget in plan:
        print(f"N = 2^{n.bit_length() - 1}, budget {budget:g} MB", flush=True)
        runs.append(memory_run(args.checkpoint, args.operator, n, budget))
        r = runs[-1]
        print(f"  peak {r['peak_mb']:.0f} MB, baseline {r['before_mb']:.0f} MB, working {r['working_mb']:.0f} MB, "
              f"{r['seconds']:.1f} s", flush=True)
    field = runs[0]["source"]
    result = {"meta": {"operator": args.operator, "operator_label": OPERATORS[args.operator][2], "field": field,
                       "sizes": [2**s for s in sizes], "max_memory_mb": args.max_memory, "quick": bool(args.quick),
                       "threads": runs[0]["threads"], "torch": torch.__version__,
                       "machine": platform.processor() or platform.machine(), "date": time.strftime("%Y-%m-%d %H:%M"),
                       "total_seconds": time.perf_counter() - t0},
              "runs": runs, "analysis": analyse(runs, args.max_memory)}
    write_report(args.out, result, markdown(result))


if __name__ == "__main__":
    sys.exit(main())
