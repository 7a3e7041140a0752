"""`--compile` against eager at the thread setting a user gets by default and at one thread.

Each thread setting runs in its own child process (OpenMP reads its thread count at
start-up, and inductor generates different kernels for one thread and for several):
"default" is the environment with ``OMP_NUM_THREADS`` / ``MKL_NUM_THREADS`` removed, as a
user who sets nothing runs hnf; "1" sets both to 1. Per setting it measures

- the field's forward pass (the default ``hnf train`` ngp field) at ``--points`` points,
  eager and through :func:`hnf_cli.fields.compiled.compile_field`, interleaved rounds,
  median times and the median of per-round ratios (eager / compiled);
- ``hnf normals CKPT --n N`` (level-set sampling + polyfit), eager and ``--compile``, as
  whole commands (wall seconds, compilation included: what a user waits for).

Writes ``<out>.json`` / ``<out>.md``; ``summary.py`` turns it into rows that are red when
``--compile`` at the default setting is slower than eager.

    python benchmarks/bench_compile.py --checkpoint runs/bunny.ckpt [--n 65536] [--points 16384]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_report  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
SETTINGS = ("default", "1")


def child_env(threads: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    if threads != "default":
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = threads
    return env


def forward_child(points: int, repeats: int) -> dict:
    """Run inside the child: eager vs compiled forward of the default field (no grad)."""
    import torch

    from hnf_cli.fields.compiled import compile_field
    from hnf_cli.fields.config import FieldConfig
    from hnf_cli.fields.field import HybridField

    torch.manual_seed(0)
    field = HybridField(FieldConfig()).eval()
    compiled = compile_field(field)
    x = torch.rand(points, 3) * 2 - 1
    with torch.no_grad():
        start = time.perf_counter()
        got = compiled(x)
        compile_seconds = time.perf_counter() - start
        max_diff = float((got - field(x)).abs().max())
        for _ in range(2):
            field(x), compiled(x)
        eager_t, comp_t = [], []
        for _ in range(repeats):
            start = time.perf_counter()
            field(x)
            eager_t.append(time.perf_counter() - start)
            start = time.perf_counter()
            compiled(x)
            comp_t.append(time.perf_counter() - start)
    return {"threads_used": torch.get_num_threads(), "points": points, "eager_ms": 1e3 * statistics.median(eager_t),
            "compiled_ms": 1e3 * statistics.median(comp_t),
            "ratio": statistics.median(e / c for e, c in zip(eager_t, comp_t)),
            "compile_seconds": compile_seconds, "max_abs_diff": max_diff, "fallback": compiled.fallback_reason}


def run_forward(threads: str, points: int, repeats: int) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child-forward", "--points", str(points),
                          "--repeats", str(repeats)], env=child_env(threads), capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_normals(threads: str, checkpoint: Path, n: int, compiled: bool, workdir: Path) -> dict:
    hnf = Path(sys.executable).with_name("hnf")
    output = workdir / f"normals-{threads}-{'compiled' if compiled else 'eager'}.h5"
    cmd = [str(hnf), "normals", str(checkpoint), "--n", str(n), "-o", str(output), "--force", "--quiet", "--json"]
    if compiled:
        cmd.append("--compile")
    start = time.perf_counter()
    out = subprocess.run(cmd, env=child_env(threads), capture_output=True, text=True, check=True)
    wall = time.perf_counter() - start
    report = json.loads(out.stdout)
    return {"wall_seconds": wall, "command_seconds": report.get("seconds"), "output": str(output)}


def markdown(result: dict) -> str:
    meta = result["meta"]
    lines = [f"`--compile` vs eager by thread setting ({meta['date']}, torch {meta['torch']}, {meta['cpus']} CPUs; "
             f"load average at start {meta['load_average']})", "",
             "| threads | forward eager ms | forward compiled ms | eager/compiled | "
             f"`hnf normals --n {meta['n']}` eager s | `--compile` s | eager/compiled |",
             "|---|---|---|---|---|---|---|"]
    for row in result["rows"]:
        f, e, c = row["forward"], row["normals_eager"], row["normals_compiled"]
        lines.append(f"| {row['threads']} ({f['threads_used']}) | {f['eager_ms']:.1f} | {f['compiled_ms']:.1f} "
                     f"| {f['ratio']:.2f}x | {e['wall_seconds']:.1f} | {c['wall_seconds']:.1f} "
                     f"| {e['wall_seconds'] / c['wall_seconds']:.2f}x |")
    lines += ["", f"Forward: default ngp field, {meta['points']} points, median of {meta['repeats']} interleaved "
              "rounds, compilation not timed. Normals: whole commands (start-up, level-set sampling, polyfit k = 256, "
              "writing; compilation included, inductor's disk cache as found). 'default' is the environment without "
              "OMP_NUM_THREADS, as a user runs hnf; the number in brackets is torch's thread count there."]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, help="field for `hnf normals` (e.g. runs/bunny.ckpt)")
    parser.add_argument("--n", type=int, default=65536, help="points of `hnf normals --n`")
    parser.add_argument("--points", type=int, default=2**14, help="points of the forward timing")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--out", type=Path, default=RESULTS / "compile")
    parser.add_argument("--workdir", type=Path, default=Path("runs/bench-compile"))
    parser.add_argument("--quick", action="store_true", help="label as a smoke run")
    parser.add_argument("--child-forward", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child_forward:
        print(json.dumps(forward_child(args.points, args.repeats)))
        return
    if args.checkpoint is None:
        parser.error("--checkpoint is required")
    import torch

    args.workdir.mkdir(parents=True, exist_ok=True)
    meta = {"date": time.strftime("%Y-%m-%d %H:%M"), "torch": torch.__version__, "cpus": os.cpu_count(),
            "machine": platform.processor() or platform.machine(), "load_average": round(os.getloadavg()[0], 2),
            "n": args.n, "points": args.points, "repeats": args.repeats, "quick": args.quick,
            "threads": "default and 1"}
    rows = []
    for threads in SETTINGS:
        print(f"threads {threads}: forward", file=sys.stderr)
        row = {"threads": threads, "forward": run_forward(threads, args.points, args.repeats)}
        for compiled in (False, True):
            print(f"threads {threads}: hnf normals{' --compile' if compiled else ''}", file=sys.stderr)
            row["normals_compiled" if compiled else "normals_eager"] = run_normals(
                threads, args.checkpoint, args.n, compiled, args.workdir)
        rows.append(row)
    result = {"meta": meta, "rows": rows}
    write_report(args.out, result, markdown(result))


if __name__ == "__main__":
    main()
