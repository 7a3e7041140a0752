"""End to end on the bunny: `hnf train` + `hnf normals --n 65536` + `hnf evaluate`, wall time and where it goes.

    python benchmarks/bench_end_to_end.py [--mesh ../shared/meshes/bunny.obj] [--checkpoint CKPT]
        [--workdir runs/bench-e2e] [--n 65536] [--evaluate-args "..."] [--warm-cache] [--plain] [--quick]
        [--out benchmarks/results/end_to_end]

Each command runs in its own subprocess, as a user would run it, with ``--json --quiet
--force`` and its outputs under ``--workdir``:

1. ``hnf train MESH -o WORKDIR/bunny.ckpt`` (defaults: ngp, 1000 steps of 2^14 points,
   a 2^20-sample pool); skipped with ``--checkpoint CKPT``, whose training summary then
   gives the training figures (marked "from the checkpoint", not timed in this run);
2. ``hnf normals CKPT --n 65536`` (defaults: 65536 points on the zero level set, polyfit
   iid k = 256, sigma = 1e-2);
3. ``hnf evaluate CKPT --mesh MESH`` (defaults: 2^18 ground-truth points, every normal
   and curvature operator, marching cubes at 256^3) plus ``--evaluate-args``.

Where the time goes. Each subprocess is the real command line (``hnf_cli.cli.main``)
started through this script, which first wraps a few library functions with timers:
the SDF pool (``prepare_source``), the training loop (``train_sdf``), checkpoint load and
save, the zero-level-set sampling (``query_points``), the normal operator
(``compute_normals``), output writing, the mesh ground truth
(``cached_mesh_ground_truth``), the operators of ``evaluate`` (``evaluate_methods``; its
report has each method's seconds) and the surface metrics (``surface_metrics``: marching
cubes, Chamfer, F-score). Interpreter start and imports (torch, hnf) are timed too; the
rest is "other" (argument checks, frames, reports). ``--plain`` runs the installed
``hnf`` script instead, with the reports' own figures only. The ground-truth cache is a
fresh folder under the work dir (``HNF_CACHE_DIR``), so the ground truth is computed as
on a first run; ``--warm-cache`` uses the user's cache.

``--quick``: a smoke run (train 100 steps of 4096 points on a 2^15 pool unless ``--checkpoint``;
1024 normals; evaluate on 512 points with marching cubes at 32^3). Writes ``<out>.json``
and ``<out>.md``.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_report  # noqa: E402

# (module, attribute, label) of the functions timed inside each command; a probe called inside
# another (load_mesh_arrays inside cached_mesh_ground_truth) counts in the inner one only
PROBES = (
    ("hnf_cli.training.data", "prepare_source", "SDF training pool"),
    ("hnf_cli.training.train", "train_sdf", "training steps"),
    ("hnf_cli.fields.checkpoint", "save_checkpoint", "checkpoint save"),
    ("hnf_cli.fields.checkpoint", "load_checkpoint", "checkpoint load"),
    ("hnf_cli.point_queries", "query_points", "zero-level-set sampling"),
    ("hnf_cli.point_queries", "compute_normals", "normal operator"),
    ("hnf_cli.io.outputs", "write_output", "output file"),
    ("hnf_cli.jobs.common", "check_reference_mesh", "mesh load + watertight check"),
    ("hnf_cli.evaluation.ground_truth", "load_mesh_arrays", "mesh load"),
    ("hnf_cli.evaluation.ground_truth", "cached_mesh_ground_truth", "mesh ground truth"),
    ("hnf_cli.evaluation.evaluate", "evaluate_methods", "operators (evaluate)"),
    ("hnf_cli.evaluation.surface", "surface_metrics", "marching cubes + Chamfer/F-score"),
)


# --------------------------------------------------------------------------- child


def child(timings_path: str, argv: list[str]) -> int:
    """Run ``hnf ARGV`` in this process with timers around :data:`PROBES`."""
    started_wall, started = time.time(), time.perf_counter()
    import torch  # noqa: F401  (timed as part of the imports)

    import hnf_cli.cli as cli

    imported = time.perf_counter()
    timers: dict[str, dict] = {}
    missing: list[str] = []
    nested: list[float] = []  # per active probe: seconds spent in probes called inside it

    def wrap(module: str, attr: str, label: str) -> None:
        try:
            mod = importlib.import_module(module)
            fn = getattr(mod, attr)
        except (ImportError, AttributeError):
            missing.append(f"{module}.{attr}")
            return

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            nested.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - t0
                inner = nested.pop()
                if nested:
                    nested[-1] += elapsed
                entry = timers.setdefault(label, {"seconds": 0.0, "calls": 0})
                entry["seconds"] += elapsed - inner  # exclusive: the parts add up to the wall time
                entry["calls"] += 1

        setattr(mod, attr, timed)

    for spec in PROBES:
        wrap(*spec)
    rc: int | str | None = 1
    try:
        rc = cli.main(argv)
    except SystemExit as exc:
        rc = exc.code
    finally:
        Path(timings_path).write_text(json.dumps({
            "child_start_wall": started_wall, "import_seconds": imported - started,
            "command_seconds": time.perf_counter() - imported, "timers": timers, "missing_probes": missing}))
    return rc if isinstance(rc, int) else (0 if rc is None else 1)


# --------------------------------------------------------------------------- parent


def run_step(name: str, hnf_args: list[str], workdir: Path, env: dict, plain: bool) -> dict:
    timings = workdir / f"{name}.timings.json"
    timings.unlink(missing_ok=True)
    if plain:
        cmd = [str(Path(sys.executable).with_name("hnf")), *hnf_args]
    else:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(timings), "--", *hnf_args]
    print(f"$ hnf {shlex.join(hnf_args)}", flush=True)
    start_wall, start = time.time(), time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"hnf {name} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    report = json.loads(proc.stdout[proc.stdout.index("{"):])
    step = {"name": name, "command": "hnf " + shlex.join(hnf_args), "wall_seconds": wall, "report": report}
    if timings.is_file():
        t = json.loads(timings.read_text())
        start_up = max(0.0, t["child_start_wall"] - start_wall)
        parts = {"interpreter start": start_up, "imports (torch, hnf)": t["import_seconds"]}
        parts.update({label: v["seconds"] for label, v in t["timers"].items()})
        parts["other"] = max(0.0, wall - sum(parts.values()))
        step.update({"breakdown": parts, "calls": {k: v["calls"] for k, v in t["timers"].items()},
                     "missing_probes": t["missing_probes"]})
    print(f"  {wall:.1f} s", flush=True)
    return step


def training_from_checkpoint(path: Path) -> dict:
    from hnf_cli.fields.checkpoint import load_checkpoint

    training = dict(load_checkpoint(path).training or {})
    config = training.pop("config", {}) or {}
    keys = ("seconds", "steps_per_second", "pool_seconds", "final_loss", "sdf_mae_holdout", "device")
    return {"checkpoint": str(path), **{k: training.get(k) for k in keys},
            "steps": config.get("steps"), "batch": config.get("batch"), "pool_size": config.get("pool_size")}


def markdown(result: dict) -> str:
    meta = result["meta"]
    lines = [f"End to end on the bunny ({meta['date']}, {meta['threads']}, {meta['machine']})"
             f"{'; QUICK smoke run' if meta['quick'] else ''}; ground truth: {meta['ground_truth_cache']}. "
             f"Total wall time of the commands: **{result['total_wall_seconds']:.0f} s**.", ""]
    ckpt_train = result.get("training_from_checkpoint")
    if ckpt_train:
        lines += [f"Training not run: field {ckpt_train['checkpoint']}; its summary: {ckpt_train['steps']} steps of "
                  f"{ckpt_train['batch']} points in {ckpt_train['seconds']:.1f} s "
                  f"({ckpt_train['steps_per_second']:.2f} steps/s), SDF pool {ckpt_train['pool_seconds']:.1f} s "
                  "(from the checkpoint, timed when it was trained, not in this run).", ""]
    lines += ["| step | command | wall (s) | where the time goes (s, % of wall) |", "|---|---|---|---|"]
    for s in result["steps"]:
        parts = s.get("breakdown") or {}
        where = "; ".join(f"{k} {v:.1f} ({100 * v / s['wall_seconds']:.0f}%)" for k, v in parts.items()
                          if v >= 0.05) or "(--plain: see the reports)"
        lines.append(f"| {s['name']} | `{s['command']}` | {s['wall_seconds']:.1f} | {where} |")
    for s in result["steps"]:
        r = s["report"]
        nan = float("nan")
        if s["name"] == "train":
            lines += ["", f"train report: {r.get('seconds', nan):.1f} s training "
                      f"({r.get('steps_per_second', nan):.2f} steps/s), pool {r.get('pool_seconds', nan):.1f} s, "
                      f"total {r.get('total_seconds', nan):.1f} s, SDF error (held out) "
                      f"{r.get('sdf_mae_holdout', nan):.2e}."]
        elif s["name"] == "normals":
            lines += ["", f"normals report: {r.get('points')} points, {r.get('seconds', nan):.1f} s "
                      f"(level set + operator), {r.get('points_per_second', nan):.0f} points/s."]
        elif s["name"] == "evaluate":
            lines += ["", f"evaluate report: {r.get('eval_points')} points, {r.get('seconds', nan):.1f} s; "
                      "per operator:", "", "| target | method | seconds | Ang (deg) | RRE |", "|---|---|---|---|---|"]
            for row in r.get("rows", []):
                ang = f"{row['ang_deg']:.3f}" if row.get("ang_deg") is not None else "-"
                rre = f"{row['rre_mean']:.4f}" if row.get("rre_mean") is not None else "-"
                lines.append(f"| {row['target']} | {row['method']} | {row['seconds']:.1f} | {ang} | {rre} |")
            if "surface" in r:
                sm = r["surface"]
                lines.append(f"\nsurface: marching cubes {sm.get('resolution')}^3, Chamfer {sm.get('chamfer'):.3e}, "
                             f"F-score {sm.get('fscore'):.4f}.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        return child(argv[1], argv[3:] if argv[2:3] == ["--"] else argv[2:])
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", type=Path, default=Path("../shared/meshes/bunny.obj"))
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="reuse this field: skip `hnf train` and report its training summary")
    parser.add_argument("--workdir", type=Path, default=Path("runs/bench-e2e"))
    parser.add_argument("--n", type=int, default=65536, help="points of `hnf normals --n`")
    parser.add_argument("--normals-args", default="", help="extra options of `hnf normals`")
    parser.add_argument("--evaluate-args", default="", help="extra options of `hnf evaluate`, e.g. "
                        "'--eval-points 16384 --mc-resolution 128' for a lighter run")
    parser.add_argument("--train-args", default="", help="extra options of `hnf train`")
    parser.add_argument("--warm-cache", action="store_true", help="use the user's ground-truth cache")
    parser.add_argument("--plain", action="store_true", help="run the installed `hnf` without the timers")
    parser.add_argument("--quick", action="store_true", help="smoke run with tiny sizes")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/end_to_end"))
    args = parser.parse_args(argv)
    if not args.mesh.is_file():
        parser.error(f"mesh {args.mesh} not found")
    work = args.workdir
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if args.warm_cache:
        cache = "the user's cache (may be warm)"
    else:
        cache_dir = work / "cache"
        shutil.rmtree(cache_dir, ignore_errors=True)
        env["HNF_CACHE_DIR"] = str(cache_dir.resolve())
        cache = "computed (fresh cache)"
    common = ["--json", "--quiet", "--force"]
    quick_train = ["--steps", "100", "--batch", "4096", "--pool-size", str(2**15)]
    train_extra = shlex.split(args.train_args) + (quick_train if args.quick else [])
    n = 1024 if args.quick else args.n
    eval_extra = (["--eval-points", "512", "--mc-resolution", "32"] if args.quick else []) \
        + shlex.split(args.evaluate_args)
    steps, from_ckpt = [], None
    if args.checkpoint is None:
        ckpt = work / "bunny.ckpt"
        steps.append(run_step("train", ["train", str(args.mesh), "-o", str(ckpt), *train_extra, *common], work, env,
                              args.plain))
    else:
        ckpt = args.checkpoint
        from_ckpt = training_from_checkpoint(ckpt)
    steps.append(run_step("normals", ["normals", str(ckpt), "--n", str(n), "-o", str(work / "bunny-normals.h5"),
                                      *shlex.split(args.normals_args), *common], work, env, args.plain))
    steps.append(run_step("evaluate", ["evaluate", str(ckpt), "--mesh", str(args.mesh), "-o",
                                       str(work / "bunny-eval.json"), *eval_extra, *common], work, env, args.plain))
    threads = env.get("OMP_NUM_THREADS")
    result = {"meta": {"mesh": str(args.mesh), "checkpoint": str(ckpt), "quick": bool(args.quick),
                       "plain": bool(args.plain), "ground_truth_cache": cache,
                       "threads": f"OMP_NUM_THREADS={threads}" if threads else "torch's default threads",
                       "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                       "date": time.strftime("%Y-%m-%d %H:%M")},
              "steps": steps, "total_wall_seconds": sum(s["wall_seconds"] for s in steps)}
    if from_ckpt is not None:
        result["training_from_checkpoint"] = from_ckpt
    write_report(args.out, result, markdown(result), default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
