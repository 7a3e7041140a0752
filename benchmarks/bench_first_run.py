"""The first run on a fresh machine (issue 35): each command with an empty compile cache, again with
a warm one, and with ``--no-compile``, wall time in a fresh process at default threads.

    python benchmarks/bench_first_run.py --checkpoint runs/bunny.ckpt --mesh ../shared/meshes/bunny.obj
        [--commands normals,render,mesh,finetune,evaluate] [--workdir runs/bench-first-run]
        [--out benchmarks/results/first-run]

The commands (issue 35's list): ``hnf normals CKPT --n 65536``, ``hnf render CKPT --methods ad,polyfit -r
512``, ``hnf mesh CKPT --resolution 256``, ``hnf finetune CKPT`` (its defaults) and ``hnf evaluate CKPT
--mesh MESH`` (its defaults). The empty cache is a new ``HNF_CACHE_DIR`` and ``TORCHINDUCTOR_CACHE_DIR``
(the runs of one command share them: the first is cold, the second warm); ``--no-compile`` runs in its
own empty cache too (its ground-truth cache is then cold as well, as for the default's first run).

First, ``--graph-costs`` (default on) measures what :mod:`hnf_cli.fields.compile_policy` assumes:
each graph's compilation with an empty cache and again with a warm one, forced (``--compile``) on
small jobs in fresh processes, read from the reports' ``compile_seconds_measured``: ``forward``
(``hnf normals --n 4096``), ``gradient`` (the same with ``--method ad``) and ``training``
(``hnf finetune --steps 20``).

Targets: cold default <= 1.05x ``--no-compile`` everywhere, and >= 1.5x faster where ``--no-compile``
takes over 120 s; warm default >= 1.5x faster where ``--no-compile`` takes over 60 s.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_report  # noqa: E402


def commands(ckpt: Path, mesh: Path, out: Path) -> dict[str, list[str]]:
    return {
        "normals": ["normals", str(ckpt), "--n", "65536", "-o", str(out / "normals.h5")],
        "render": ["render", str(ckpt), "--methods", "ad,polyfit", "-r", "512", "-o", str(out / "render.png")],
        "mesh": ["mesh", str(ckpt), "--resolution", "256", "-o", str(out / "mesh.ply")],
        "finetune": ["finetune", str(ckpt), "-o", str(out / "tuned.ckpt")],
        "evaluate": ["evaluate", str(ckpt), "--mesh", str(mesh), "-o", str(out / "eval.json")],
    }


def run(args: list[str], cache: Path) -> tuple[float, dict]:
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    env.update(HNF_CACHE_DIR=str(cache), TORCHINDUCTOR_CACHE_DIR=str(cache / "inductor"))
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "hnf_cli", *args, "--force", "--quiet", "--json"], env=env,
                          capture_output=True, text=True)
    seconds = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"hnf {' '.join(args)} failed: {done.stderr[-500:]}")
    try:
        report = json.loads(done.stdout)
    except ValueError:
        report = {}
    return seconds, report


def _measured(report: dict, path: tuple[str | int, ...]) -> float | None:
    """``report["compile"][path...]``, or None where the report does not have it."""
    entry: object = report.get("compile", {})
    for key in path:
        try:
            entry = entry[key]  # type: ignore[index]
        except (KeyError, IndexError, TypeError):
            return None
    return float(entry) if isinstance(entry, (int, float)) else None


def graph_costs(ckpt: Path, workdir: Path) -> dict[str, dict[str, float | None]]:
    """Cold and warm compilation seconds of each graph, forced, in fresh processes."""
    jobs = {"forward": (["normals", str(ckpt), "--n", "4096", "-o", str(workdir / "g.h5"), "--compile"],
                        ("forward", "compile_seconds_measured")),
            "gradient": (["normals", str(ckpt), "--n", "4096", "--method", "ad", "-o", str(workdir / "g.h5"),
                          "--compile"], ("gradient", "compile_seconds_measured")),
            "training": (["finetune", str(ckpt), "--steps", "20", "-o", str(workdir / "g.ckpt"), "--compile"],
                         ("steps", 0, "compile_seconds_measured"))}
    costs = {}
    for graph, (command, path) in jobs.items():
        with tempfile.TemporaryDirectory(dir=workdir) as cache:
            cold_total, cold = run(command, Path(cache))
            warm_total, warm = run(command, Path(cache))
        costs[graph] = {"cold": _measured(cold, path), "warm": _measured(warm, path), "cold_total": cold_total,
                        "warm_total": warm_total}
        print(f"  graph {graph:<9} compile cold {costs[graph]['cold']} s, warm {costs[graph]['warm']} s "
              f"(runs {cold_total:.1f} / {warm_total:.1f} s)", flush=True)
    return costs


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("runs/bunny.ckpt"))
    parser.add_argument("--mesh", type=Path, default=Path("../shared/meshes/bunny.obj"))
    parser.add_argument("--commands", default="normals,render,mesh,finetune,evaluate")
    parser.add_argument("--workdir", type=Path, default=Path("runs/bench-first-run"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/first-run"))
    parser.add_argument("--graph-costs", action=argparse.BooleanOptionalAction, default=True)
    args = parser.parse_args(argv)
    args.workdir.mkdir(parents=True, exist_ok=True)
    costs = graph_costs(args.checkpoint, args.workdir) if args.graph_costs else {}
    rows = []
    for name in [c for c in args.commands.split(",") if c]:
        with tempfile.TemporaryDirectory(dir=args.workdir) as default_cache, \
                tempfile.TemporaryDirectory(dir=args.workdir) as eager_cache:
            command = commands(args.checkpoint, args.mesh, args.workdir)[name]
            cold, cold_report = run(command, Path(default_cache))
            warm, warm_report = run(command, Path(default_cache))
            eager, _ = run([*command, "--no-compile"], Path(eager_cache))
        row = {"command": name, "args": command, "cold": cold, "warm": warm, "no_compile": eager,
               "cold_compile": cold_report.get("compile"), "warm_compile": warm_report.get("compile"),
               "cold_ok": cold <= 1.05 * eager and (eager <= 120 or eager / cold >= 1.5),
               "warm_ok": eager <= 60 or eager / warm >= 1.5}
        rows.append(row)
        print(f"  {name:<9} cold {cold:7.1f} s  warm {warm:7.1f} s  --no-compile {eager:7.1f} s", flush=True)
    lines = [f"First runs ({time.strftime('%Y-%m-%d %H:%M')}, {args.checkpoint}, default threads, a fresh process "
             "each; cold: empty HNF_CACHE_DIR and TORCHINDUCTOR_CACHE_DIR).", "",
             "| command | default, empty cache | default, warm cache | --no-compile | cold target | warm target |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['command']} | {r['cold']:.1f} s | {r['warm']:.1f} s | {r['no_compile']:.1f} s | "
                     f"{'met' if r['cold_ok'] else 'MISSED'} | {'met' if r['warm_ok'] else 'MISSED'} |")
    if costs:
        lines += ["", "| graph | compilation, empty cache | warm cache |", "|---|---|---|"]
        lines += [f"| {g} | {c['cold']} s | {c['warm']} s |" for g, c in costs.items()]
    write_report(args.out, {"rows": rows, "graph_costs": costs}, "\n".join(lines))


if __name__ == "__main__":
    main()
