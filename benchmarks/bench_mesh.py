"""`hnf mesh` on the bunny: vertex-normal accuracy against the mesh, wall time, peak memory.

Runs the command as a user would (subprocesses, default threads, defaults otherwise):

- 256^3 with the default polyfit normals and with ``--normals fd``, both with ``--mesh`` (the
  report holds the error of the written normals and of the mesh's own area-weighted normals);
- 512^3 with the defaults, for the peak RSS (each command's ``ru_maxrss``, read by a fresh
  parent process per run).

Writes ``<out>.json`` / ``<out>.md``; ``summary.py`` turns them into target rows.

    python benchmarks/bench_mesh.py --checkpoint runs/bunny.ckpt --mesh ../shared/meshes/bunny.obj
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_report  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


PEAK_WRAPPER = ("import json, resource, subprocess, sys; p = subprocess.run(sys.argv[1:], capture_output=True, "
                "text=True); print(json.dumps({'rc': p.returncode, 'stdout': p.stdout, 'stderr': p.stderr[-2000:], "
                "'peak_kb': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))")
"""Runs one command in a fresh Python parent, whose children's ``ru_maxrss`` is then that command's peak."""


def run_mesh(checkpoint: Path, output: Path, args: list[str]) -> dict:
    """One `hnf mesh` child: its report, wall seconds and peak RSS (MB)."""
    hnf = Path(sys.executable).with_name("hnf")
    cmd = [str(hnf), "mesh", str(checkpoint), "-o", str(output), "--force", "--quiet", "--json", *args]
    start = time.perf_counter()
    out = json.loads(subprocess.run([sys.executable, "-c", PEAK_WRAPPER, *cmd], capture_output=True, text=True,
                                    check=True).stdout)
    wall = time.perf_counter() - start
    if out["rc"] != 0:
        raise SystemExit(f"hnf mesh failed ({out['rc']}): {out['stderr']}")
    return {"args": args, "wall_seconds": wall, "peak_rss_mb": out["peak_kb"] / 1024,
            "report": json.loads(out["stdout"])}


def markdown(result: dict) -> str:
    meta, runs = result["meta"], result["runs"]
    lines = [f"`hnf mesh` on the bunny ({meta['date']}, {meta['cpus']} CPUs, load average at start "
             f"{meta['load_average']})", "",
             "| run | vertices | watertight | normal error (deg) | mesh's own normals (deg) | wall s | peak RSS MB |",
             "|---|---|---|---|---|---|---|"]
    for name, run in runs.items():
        r = run["report"]
        ref = r.get("reference") or {}
        err = ref.get("normal_error", {}).get("ang_deg")
        own = ref.get("mesh_normal_error", {}).get("ang_deg")
        rss = run["peak_rss_mb"]
        lines.append(f"| {name} | {r['vertices']} | {r['watertight']} | {'-' if err is None else f'{err:.3f}'} "
                     f"| {'-' if own is None else f'{own:.3f}'} | {run['wall_seconds']:.1f} "
                     f"| {'-' if rss is None else f'{rss:.0f}'} |")
    lines += ["", "Whole commands with the default thread setting (compilation included, inductor's disk cache "
              "as found); errors: mean angle to the reference's area-weighted normals at each vertex's closest "
              "point."]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--mesh", type=Path, required=True, help="the reference mesh (the bunny)")
    parser.add_argument("--resolution", type=int, default=256)
    parser.add_argument("--large", type=int, default=512, help="resolution of the memory run (0: skip)")
    parser.add_argument("--out", type=Path, default=RESULTS / "mesh")
    parser.add_argument("--workdir", type=Path, default=Path("runs/bench-mesh"))
    parser.add_argument("--quick", action="store_true", help="label as a smoke run")
    args = parser.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    meta = {"date": time.strftime("%Y-%m-%d %H:%M"), "cpus": os.cpu_count(),
            "load_average": round(os.getloadavg()[0], 2), "resolution": args.resolution, "large": args.large,
            "quick": args.quick, "threads": "default"}
    runs = {}
    r = args.resolution
    for name, extra in ((f"polyfit {r}^3", []), (f"fd {r}^3", ["--normals", "fd"])):
        print(f"hnf mesh: {name}", file=sys.stderr)
        runs[name] = run_mesh(args.checkpoint, args.workdir / f"{name.split()[0]}-{r}.ply",
                              ["--resolution", str(r), "--mesh", str(args.mesh), *extra])
    if args.large:
        name = f"polyfit {args.large}^3"
        print(f"hnf mesh: {name}", file=sys.stderr)
        runs[name] = run_mesh(args.checkpoint, args.workdir / f"polyfit-{args.large}.ply",
                              ["--resolution", str(args.large)])
    result = {"meta": meta, "runs": runs}
    write_report(args.out, result, markdown(result))


if __name__ == "__main__":
    main()
