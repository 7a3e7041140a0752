"""The performance report of `make bench`: every target of issue 6, measured figure, met or not.

    python benchmarks/summary.py [--results benchmarks/results] [--quick] [--gpu-note TEXT]

Reads the results JSON files present in ``--results`` (``fields.json`` from
bench_fields.py, ``operator_speed.json`` and ``operator_accuracy.json`` from the
operator benchmarks, ``samples.json``, ``memory.json``, ``end_to_end.json``) and writes
``bench.json`` and ``bench.md`` there: one table "target | measured | met?" with a row for
every target of the issue, a table of the inputs (date, threads, smoke or not), and the
detail tables of each benchmark (their own ``.md`` files). A missing input gives "not
run" in its rows; a smoke input (``--quick``) is flagged in its rows. Every figure is a
ratio measured side by side in one process or a size, never an absolute time compared
across runs (except the end-to-end wall times, which are reported as they are).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
INPUTS = {
    "fields": ("fields.json", "bench_fields.py (make bench-fields)"),
    "operator_speed": ("operator_speed.json", "operator_speed.py (make bench-operators)"),
    "operator_accuracy": ("operator_accuracy.json", "operator_accuracy.py (make bench-operators)"),
    "samples": ("samples.json", "bench_samples.py (make bench-samples)"),
    "memory": ("memory.json", "bench_memory.py (make bench-memory)"),
    "end_to_end": ("end_to_end.json", "bench_end_to_end.py (make bench-end-to-end)"),
    "compile": ("compile.json", "bench_compile.py (make bench-compile)"),
    "mesh": ("mesh.json", "bench_mesh.py (make bench-mesh)"),
    "gradients": ("gradients.json", "bench_gradients.py (make bench-gradients)"),
}
DETAILS = (("Fields: evaluation, training step, fine-tuning step", "fields"),
           ("Operators: fit overhead, hnf vs the authors' set-up, memory at k = 256", "operator_speed"),
           ("Samples needed (accuracy against k)", "samples"),
           ("Memory at 2^14 and 2^22 queries", "memory"),
           ("End to end", "end_to_end"),
           ("`--compile` by thread setting", "compile"),
           ("`hnf mesh`", "mesh"),
           ("Differentiating steps (fine-tuning, eikonal, GAD) and the batched hash encoding", "gradients"),
           ("Operator accuracy", "operator_accuracy"))
NOT_RUN = "not run"
GPU_NOTE = ("no GPU is lent to this task: nothing in this report ran with `--device cuda`, and no GPU "
            "figure is claimed")


def load_inputs(results: Path) -> dict[str, dict | None]:
    out: dict[str, dict | None] = {}
    for key, (name, _) in INPUTS.items():
        path = results / name
        try:
            out[key] = json.loads(path.read_text()) if path.is_file() else None
        except (OSError, json.JSONDecodeError):
            out[key] = None
    return out


def _row(target: str, measured: str, met: str, source: str, note: str = "") -> dict:
    return {"target": target, "measured": measured, "met": met, "source": source, "note": note}


def _yes(ok: bool) -> str:
    return "yes" if ok else "NO"


def _smoke(data: dict | None) -> str:
    return " [smoke run]" if data and (data.get("meta") or {}).get("quick") else ""


def _ngp(fields: dict) -> dict | None:
    return next((r for r in fields.get("rows", []) if r.get("arch") == "ngp"), None)


def target_rows(inp: dict[str, dict | None], gpu_note: str = GPU_NOTE, results: Path = RESULTS) -> list[dict]:
    rows: list[dict] = []
    fields, speed, samples = inp.get("fields"), inp.get("operator_speed"), inp.get("samples")
    memory, e2e = inp.get("memory"), inp.get("end_to_end")

    # ---- training and fine-tuning steps
    ngp = _ngp(fields) if fields else None
    t = "Training step, ngp, 2^14 points: >= 3x the reference (loop per level, dense Adam)"
    if ngp is None:
        rows.append(_row(t, NOT_RUN, NOT_RUN, "fields.json"))
    else:
        measured = (f"{ngp['step_ratio']:.2f}x ({ngp['steps_per_s']:.2f} vs {ngp['ref_steps_per_s']:.2f} "
                    f"steps/s at {ngp['points']} points)")
        best, note = ngp["step_ratio"], f"field evaluation alone {ngp['eval_ratio']:.2f}x"
        if "compiled_step_ratio" in ngp and not ngp.get("compiled_fallback"):
            best = max(best, ngp["compiled_step_ratio"])
            measured += (f"; with --compile {ngp['compiled_step_ratio']:.2f}x ({ngp['compiled_steps_per_s']:.2f} vs "
                         f"{ngp['compiled_ref_steps_per_s']:.2f} steps/s)")
            note += f"; one-off compilation {ngp['compile_seconds']:.0f} s (not timed)"
        rows.append(_row(t, measured, _yes(best >= 3), "fields.json", note))
    t = "Fine-tuning (double-backward) step, ngp, 2^14 points: >= 2x its reference"
    if ngp is None or "ft_ratio" not in ngp:
        rows.append(_row(t, NOT_RUN, NOT_RUN, "fields.json",
                         "" if ngp is None else "fields.json predates the fine-tuning column: rerun bench-fields"))
    else:
        rows.append(_row(t, f"{ngp['ft_ratio']:.2f}x ({ngp['ft_steps_per_s']:.2f} vs {ngp['ref_ft_steps_per_s']:.2f} "
                         "steps/s)", _yes(ngp["ft_ratio"] >= 2), "fields.json"))

    # ---- operators vs the authors' set-up
    for key, what, metric in (("versus_reference", "Normals", "ang_deg"),
                              ("curvature_versus_reference", "Mean curvature", "rre_mean")):
        t = (f"{what} at the accuracy of the authors' set-up (reference field, iid k = 256, per-query least "
             "squares): >= 5x faster end to end")
        part = (speed or {}).get(key)
        if part is None:
            rows.append(_row(t, NOT_RUN, NOT_RUN, "operator_speed.json"))
            continue
        names, unit = part["names"], " deg" if metric == "ang_deg" else " RRE"
        ref_err = part[f"reference_{metric}"]
        chosen_err = part[f"chosen_{metric}"]
        measured = (f"{part['speedup']:.2f}x ({names['reference']} -> {names['hnf_fast']}; "
                    f"{ref_err:.3f} -> {chosen_err:.3f}{unit})")
        best = part["speedup"]
        if "compiled_speedup" in part and not part.get("compiled_fallback"):
            best = max(best, part["compiled_speedup"])
            measured += f"; with --compile {part['compiled_speedup']:.2f}x ({names['hnf_compiled']})"
        met = _yes(best >= 5 and part["claim_holds_accuracy"])
        note = (f"faster field {part['field_speedup']:.2f}x x fewer samples {part['sample_speedup']:.2f}x"
                + (f" x compiled {part['compile_gain']:.2f}x (one-off {part['compile_seconds']:.0f} s compile, "
                   "not timed)" if "compile_gain" in part else "")
                + f"; accuracy criterion {'met' if part['claim_holds_accuracy'] else 'NOT met'}; "
                f"{part['queries']} queries")
        rows.append(_row(t, measured + _smoke(speed), met, "operator_speed.json", note))

    # ---- fit overhead
    t = "Polynomial fit within 1.15x of the k field evaluations it needs (k = 256)"
    part = (speed or {}).get("fit_overhead")
    if part is None:
        rows.append(_row(t, NOT_RUN, NOT_RUN, "operator_speed.json"))
    else:
        ratios = {r["sampler"]: r["ratio"] for r in part["rows"]}
        work = {r["sampler"]: r["ratio_from_overhead"] for r in part["rows"]}
        rows.append(_row(t, ", ".join(f"{s} {v:.3f}" for s, v in ratios.items()) + _smoke(speed),
                         _yes(max(ratios.values()) <= 1.15), "operator_speed.json",
                         "from the fit's own work on a free field: "
                         + ", ".join(f"{s} {v:.3f}" for s, v in work.items())))

    # ---- samples
    t = "Samples: Sobol and shared stencils reach iid k = 256 accuracy (mean angle within 3%) at k <= 64"
    if samples is None:
        rows.append(_row(t, NOT_RUN, NOT_RUN, "samples.json"))
        rows.append(_row("Accuracy-versus-k curve as a plot", NOT_RUN, NOT_RUN, "samples.png"))
    else:
        per = samples["analysis"]["per_sampler"]
        ks = {s: per.get(s, {}).get("k_min") for s in ("sobol", "shared")}
        measured = ", ".join(f"{s} k = {k if k else 'none <= 256'}" for s, k in ks.items())
        ok = all(k is not None and k <= 64 for k in ks.values())
        meta = samples["meta"]
        note = (f"iid k = 256: {samples['analysis']['reference_ang_deg']:.4f} deg; {meta['points']} points, "
                f"{len(meta['seeds'])} seed(s), k in {meta['ks']}")
        rows.append(_row(t, measured + _smoke(samples), _yes(ok), "samples.json", note))
        plot = meta.get("plot", "samples.png")
        rows.append(_row("Accuracy-versus-k curve as a plot", f"`{Path(plot).name}`" + _smoke(samples),
                         _yes((results / Path(plot).name).is_file() or Path(plot).is_file()), "samples.png"))

    # ---- end to end
    t = "End to end: `hnf train` (defaults) + `hnf normals --n 65536` + `hnf evaluate` on the bunny, wall time"
    if e2e is None:
        rows.append(_row(t, NOT_RUN, NOT_RUN, "end_to_end.json"))
    else:
        steps = e2e["steps"]
        parts = " + ".join(f"{s['name']} {s['wall_seconds']:.0f} s" for s in steps)
        trained = e2e.get("training_from_checkpoint")
        if trained:
            parts = f"(train {trained['seconds']:.0f} s from the checkpoint) + " + parts
        biggest = []
        for s in steps:
            br = {k: v for k, v in (s.get("breakdown") or {}).items() if k != "other"}
            if br:
                k, v = max(br.items(), key=lambda kv: kv[1])
                biggest.append(f"{s['name']}: {k} {100 * v / s['wall_seconds']:.0f}%")
        rows.append(_row(t, f"{parts} = {e2e['total_wall_seconds']:.0f} s" + _smoke(e2e), "reported",
                         "end_to_end.json", "largest share: " + "; ".join(biggest) if biggest else ""))

    # ---- memory
    t1 = "Memory: peak RSS stays under `--max-memory` (per-chunk working memory vs the budget)"
    t2 = "Memory: peak RSS the same within 20% for 2^14 and 2^22 queries"
    if memory is None:
        rows.append(_row(t1, NOT_RUN, NOT_RUN, "memory.json"))
        rows.append(_row(t2, NOT_RUN, NOT_RUN, "memory.json"))
    else:
        a, runs = memory["analysis"], memory["runs"]
        worst = max(runs, key=lambda r: r["working_mb"] / r["budget_mb"])
        rows.append(_row(t1, f"working memory at most {worst['working_mb']:.0f} MB of a {worst['budget_mb']:g} MB "
                         f"budget (2^{worst['n'].bit_length() - 1} queries); whole-process peaks "
                         + ", ".join(f"{r['peak_mb']:.0f} MB" for r in runs) + _smoke(memory),
                         _yes(a["all_under_budget"]), "memory.json",
                         f"operator {memory['meta']['operator_label']}; budgets "
                         + ", ".join(sorted({f"{r['budget_mb']:g} MB" for r in runs}))))
        sizes = f"2^{a['small_n'].bit_length() - 1} vs 2^{a['large_n'].bit_length() - 1}"
        rows.append(_row(t2, f"{a['peak_ratio']:.3f} ({sizes}, whole process)" + _smoke(memory),
                         _yes(a["same_within_tolerance"]), "memory.json",
                         f"{a['peak_ratio_without_io']:.3f} without the N-proportional input points and output "
                         "gradients (12 bytes per query each)"))

    # ---- --compile at the user's default thread setting (a guard: summary.py exits 1 when missed)
    rows += compile_rows(inp.get("compile"))

    # ---- hnf mesh
    rows += mesh_rows(inp.get("mesh"))

    # ---- fine-tuning, eikonal, GAD, batched hash encoding
    rows += gradient_rows(inp.get("gradients"))

    # ---- GPU
    rows.append(_row("GPU: everything runs with `--device cuda`, measured by one short script where a GPU is lent",
                     NOT_RUN, NOT_RUN, "-", gpu_note))
    return rows


COMPILE_GUARD = "`--compile` at the default thread setting"


def compile_rows(data: dict | None) -> list[dict]:
    """Rows of bench_compile.py: compiled must beat eager where the user sets no thread count."""
    targets = (f"{COMPILE_GUARD}: field forward faster than eager",
               f"{COMPILE_GUARD}: `hnf normals --n N` faster than eager",
               f"{COMPILE_GUARD}: compiled forward faster than compiled with one thread")
    if data is None:
        return [_row(t, NOT_RUN, NOT_RUN, "compile.json") for t in targets]
    by = {r["threads"]: r for r in data["rows"]}
    default, one = by["default"], by["1"]
    fwd, fwd1 = default["forward"], one["forward"]
    normals = default["normals_eager"]["wall_seconds"] / default["normals_compiled"]["wall_seconds"]
    normals1 = one["normals_eager"]["wall_seconds"] / one["normals_compiled"]["wall_seconds"]
    n, smoke = data["meta"]["n"], _smoke(data)
    load = f"load average {data['meta'].get('load_average', '?')} at start"
    return [
        _row(targets[0], f"{fwd['ratio']:.2f}x ({fwd['eager_ms']:.1f} vs {fwd['compiled_ms']:.1f} ms, "
             f"{fwd['threads_used']} threads, {fwd['points']} points)" + smoke, _yes(fwd["ratio"] > 1),
             "compile.json", f"one thread: {fwd1['ratio']:.2f}x; {load}"),
        _row(targets[1], f"{normals:.2f}x ({default['normals_eager']['wall_seconds']:.1f} vs "
             f"{default['normals_compiled']['wall_seconds']:.1f} s, n = {n})" + smoke, _yes(normals > 1),
             "compile.json", f"one thread: {normals1:.2f}x; compilation included"),
        _row(targets[2], f"{fwd1['compiled_ms'] / fwd['compiled_ms']:.2f}x ({fwd['compiled_ms']:.1f} ms with "
             f"{fwd['threads_used']} threads vs {fwd1['compiled_ms']:.1f} ms with one)" + smoke,
             _yes(fwd["compiled_ms"] < fwd1["compiled_ms"]), "compile.json",
             "on a shared 2-core machine a second job takes the second core; " + load),
    ]


def mesh_rows(data: dict | None) -> list[dict]:
    """Rows of bench_mesh.py: the targets of the `hnf mesh` issue."""
    targets = ("`hnf mesh` bunny 256^3: polyfit vertex normals <= 0.5x the error of the mesh's own normals, and "
               "below FD's",
               "`hnf mesh` bunny 256^3, defaults: wall time <= 60 s",
               "`hnf mesh` bunny 512^3: peak RSS <= 2 GB")
    if data is None:
        return [_row(t, NOT_RUN, NOT_RUN, "mesh.json") for t in targets]
    runs, meta, smoke = data["runs"], data["meta"], _smoke(data)
    r, big = meta["resolution"], meta.get("large")
    targets = tuple(t.replace("256^3", f"{r}^3").replace("512^3", f"{big or 512}^3") for t in targets)
    poly, fd = runs[f"polyfit {r}^3"], runs[f"fd {r}^3"]
    err = poly["report"]["reference"]["normal_error"]["ang_deg"]
    own = poly["report"]["reference"]["mesh_normal_error"]["ang_deg"]
    fd_err = fd["report"]["reference"]["normal_error"]["ang_deg"]
    rows = [_row(targets[0], f"{err / own:.2f}x ({err:.3f} vs {own:.3f} deg; fd {fd_err:.3f} deg)" + smoke,
                 _yes(err <= 0.5 * own and err < fd_err), "mesh.json", f"{poly['report']['vertices']} vertices"),
            _row(targets[1], f"{poly['wall_seconds']:.1f} s" + smoke, _yes(poly["wall_seconds"] <= 60), "mesh.json",
                 "stages: " + ", ".join(f"{k} {v:.1f} s" for k, v in poly["report"]["seconds"].items())
                 + f"; load average {meta.get('load_average', '?')} at start")]
    large = runs.get(f"polyfit {big}^3") if big else None
    if large is None:
        rows.append(_row(targets[2], NOT_RUN, NOT_RUN, "mesh.json"))
    else:
        rows.append(_row(targets[2], f"{large['peak_rss_mb']:.0f} MB ({big}^3, {large['report']['vertices']} "
                         "vertices)" + smoke, _yes(large["peak_rss_mb"] <= 2048), "mesh.json",
                         f"{large['wall_seconds']:.0f} s"))
    return rows


GRADIENT_TARGETS = (
    # (target, rows of gradients.json whose best ratio counts, threshold, ratio is floor / ours)
    ("fine-tuning step >= 3x its straightforward reference (double backward, plain Adam)",
     ("finetune: reference vs hnf eager", "finetune: reference vs hnf compiled"), 3.0),
    ("eikonal training step >= 3x its straightforward reference",
     ("eikonal: reference vs hnf eager", "eikonal: reference vs hnf compiled"), 3.0),
    ("vs a pure-PyTorch batched hash encoding, eager, one thread: forward >= 3x", ("batched: forward",), 3.0),
    ("vs the batched hash encoding: training step >= 4x", ("batched: training step",), 4.0),
    ("vs the batched hash encoding: eikonal step >= 4x (hnf through value_and_gradient)",
     ("batched: eikonal step",), 4.0),
    ("compiled forward within 1.3x of the gather floor", ("gather floor vs hnf compiled forward",), 1 / 1.3),
    ("GAD >= 3x faster than the eager GAD before (autograd per sample), equal results",
     ("GAD: before (autograd) vs value_and_gradient eager", "GAD: before (autograd) vs value_and_gradient compiled"),
     3.0),
    ("GAD >= 3x faster than the issue's eager GAD (autograd through the encoding of --before)",
     ("before/after: GAD at",), 3.0),
)


def gradient_rows(data: dict | None) -> list[dict]:
    """Rows of bench_gradients.py (one thread, side by side); the best of eager / compiled counts."""
    if data is None:
        return [_row(t, NOT_RUN, NOT_RUN, "gradients.json") for t, _, _ in GRADIENT_TARGETS]
    found, meta, smoke = data["rows"], data["meta"], _smoke(data)
    load = f"load average {meta['load_average_start'][0]} at start"
    out = []
    for target, names, threshold in GRADIENT_TARGETS:
        # a name ending in "at" is a prefix (the before/after rows carry the commit)
        parts = [(n, r) for n, r in found.items() if n in names or any(
            p.endswith(" at") and n.startswith(p) for p in names)]
        if not parts:
            out.append(_row(target, NOT_RUN, NOT_RUN, "gradients.json"))
            continue
        best = max(r["ratio"] for _, r in parts)
        measured = "; ".join(f"{n.split(' vs ')[-1]} {r['ratio']:.2f}x ({r['reference_ms']:.0f} vs "
                             f"{r['ours_ms']:.0f} ms)" for n, r in parts)
        if "floor" in target:
            floor = parts[0][1]
            measured = f"{1 / best:.2f}x the floor ({floor['ours_ms']:.1f} vs {floor['reference_ms']:.1f} ms)"
        out.append(_row(target, measured + smoke, _yes(best >= threshold), "gradients.json", load))
    for name in ("finetune: hnf before (double backward) vs after (eager)",
                 "eikonal: hnf before (double backward) vs after (eager)"):
        if name in found:
            r = found[name]
            out.append(_row(name.replace(":", " step:"), f"{r['ratio']:.2f}x ({r['reference_ms']:.0f} vs "
                            f"{r['ours_ms']:.0f} ms)" + smoke, "reported", "gradients.json", load))
    return out


def guard_failures(report: dict) -> list[str]:
    """Targets whose miss must fail `make bench` (a regression that would otherwise go unseen)."""
    return [r["target"] for r in report["targets"] if r["target"].startswith(COMPILE_GUARD) and r["met"] == "NO"
            and "one thread" not in r["target"]]


def input_rows(inp: dict[str, dict | None]) -> list[dict]:
    rows = []
    for key, (name, producer) in INPUTS.items():
        data = inp.get(key)
        if data is None:
            rows.append({"file": name, "producer": producer, "date": NOT_RUN, "threads": "-", "quick": False})
            continue
        meta = data.get("meta", {})
        rows.append({"file": name, "producer": producer, "date": meta.get("date", "?"),
                     "threads": meta.get("threads", "?"), "quick": bool(meta.get("quick"))})
    return rows


def build(results: Path = RESULTS, *, quick: bool = False, gpu_note: str = GPU_NOTE) -> dict:
    inp = load_inputs(results)
    targets = target_rows(inp, gpu_note, results)
    return {"meta": {"date": time.strftime("%Y-%m-%d %H:%M"), "results": str(results), "quick": quick},
            "targets": targets, "inputs": input_rows(inp),
            "counts": {m: sum(r["met"] == m for r in targets) for m in ("yes", "NO", NOT_RUN, "reported")}}


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def markdown(report: dict, results: Path = RESULTS) -> str:
    meta, c = report["meta"], report["counts"]
    lines = ["# Performance report (`make bench`)", "",
             f"Assembled {meta['date']} from `{meta['results']}`."
             + (" **SMOKE RUN (BENCH_QUICK=1): tiny sizes and single repeats; the figures are not measurements.**"
                if meta["quick"] else ""),
             "Ratios are ours / reference, measured interleaved in one process (the machine is shared and noisy); "
             "read them, not the absolute seconds.", "",
             f"Targets met: {c['yes']}, missed: {c['NO']}, not run: {c[NOT_RUN]}, reported without a numeric "
             f"target: {c['reported']}.", "",
             "| # | target | measured | met? | notes |", "|---|---|---|---|---|"]
    for i, r in enumerate(report["targets"], 1):
        met = f"**{r['met']}**" if r["met"] == "NO" else r["met"]
        lines.append(f"| {i} | {_cell(r['target'])} | {_cell(r['measured'])} | {met} | {_cell(r['note'])} |")
    lines += ["", "Inputs:", "", "| file | made by | date | torch threads | smoke |", "|---|---|---|---|---|"]
    for r in report["inputs"]:
        lines.append(f"| {r['file']} | {r['producer']} | {r['date']} | {r['threads']} | "
                     f"{'yes' if r['quick'] else '-'} |")
    for title, key in DETAILS:
        md = results / f"{INPUTS[key][0][:-5]}.md"
        lines += ["", f"## {title}", ""]
        lines.append(md.read_text().rstrip() if md.is_file() else f"{NOT_RUN} (no `{md.name}`)")
        if key == "samples" and (results / "samples.png").is_file():
            lines += ["", "![mean angle error against k](samples.png)"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--quick", action="store_true", help="label the report as a smoke run")
    parser.add_argument("--gpu-note", default=GPU_NOTE, help="text of the GPU row")
    args = parser.parse_args(argv)
    report = build(args.results, quick=args.quick, gpu_note=args.gpu_note)
    text = markdown(report, args.results)
    args.results.mkdir(parents=True, exist_ok=True)
    (args.results / "bench.json").write_text(json.dumps(report, indent=2))
    (args.results / "bench.md").write_text(text)
    print(text.split("\nInputs:")[0])
    failed = guard_failures(report)
    if failed:
        print("\nFAILED (make bench): " + "; ".join(failed), file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
