"""Scaling out (issue 19): streamed memory, Dask throughput, per-task overhead, a cluster model.

    python benchmarks/bench_scale.py --checkpoint runs/bunny.ckpt [--quick] [--out benchmarks/results/scale]

Every figure comes from ``hnf normals`` run as a child process, the way a user runs it, on
uniform points in the field's cube [-0.9, 0.9]^3 (mesh frame) written to an HDF5 file block
by block. The operator is cheap so that 2^24 queries finish in minutes on 2 cores: central
differences (``-m fd``, h = 2/128: 7 field evaluations per query with the sdf) and
``--no-compile`` (the automatic --compile would switch on at the large size only and change
what is compared).

1. Peak RSS of the whole ``hnf`` process (``ru_maxrss`` of a wrapper's only child) at
   2^16 and 2^24 queries, ``--points pts.h5 -o out.h5``. Target: within 1.15x.
2. Throughput on 2^20 queries (blocks of 2^16, 16 tasks): one process (``OMP_NUM_THREADS=1``),
   ``--workers 1`` and ``--workers 2`` (one thread each); the Dask figures use the time from
   the first task submitted to the last block written (``streamed.wall_seconds``: no cluster
   start-up). Target: workers 2 >= 1.7x workers 1.
3. Per-task overhead: 2^14 queries in blocks of 256 (64 tasks) on ``--workers 1``:
   wall / tasks - mean task compute time.
4. The client's own cost per block (read 2^16 points from HDF5, write the outputs), measured
   in this process: the ceiling of one client's throughput, whatever the cluster.
5. A model of a cluster of W single-thread workers (M machines x cores): from 2-4,
   T(W) = ceil(blocks / W) * (t_task + overhead), capped by the client's per-block cost.

The load average (os.getloadavg) is recorded before and after: on a shared machine the
throughput figures are polluted and need a quiet rerun. ``--quick``: 2^12/2^16 queries for
the memory, 2^14 for the throughput (a smoke run). Writes ``<out>.json`` and ``<out>.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_report  # noqa: E402

MIB = 2**20
METHOD = ["-m", "fd", "--no-compile"]
_WRAPPER = ("import json, resource, subprocess, sys, time; t = time.perf_counter(); "
            "rc = subprocess.run(sys.argv[1:]).returncode; s = time.perf_counter() - t; "
            "print(json.dumps({'rc': rc, 'seconds': s, "
            "'maxrss': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024}))")


def make_points(path: Path, n: int, center: np.ndarray, scale: float, block: int = 2**20) -> Path:
    """``n`` uniform points of the normalised cube [-0.9, 0.9]^3, in the mesh frame, written block by block."""
    import h5py

    if path.exists():
        return path
    rng = np.random.default_rng(0)
    tmp = path.with_suffix(".tmp.h5")
    with h5py.File(tmp, "w") as f:
        ds = f.create_dataset("points", shape=(n, 3), dtype="f8", chunks=(min(n, 2**15), 3))
        for a in range(0, n, block):
            b = min(a + block, n)
            ds[a:b] = rng.uniform(-0.9, 0.9, size=(b - a, 3)) / scale + center
    tmp.replace(path)
    return path


def run_hnf(args: list[str], threads: int | None = None) -> dict:
    """Run ``hnf ARGS --json`` in a wrapper; wall seconds, peak RSS of the hnf process, its report."""
    env = dict(os.environ)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    hnf = str(Path(sys.executable).with_name("hnf"))
    out = subprocess.run([sys.executable, "-c", _WRAPPER, hnf, *args, "--json", "--quiet", "--force"], env=env,
                         capture_output=True, text=True)
    lines = out.stdout.strip().splitlines()
    if out.returncode or not lines:
        raise SystemExit(f"hnf {' '.join(args)} failed:\n{out.stderr[-2000:]}")
    wrapper = json.loads(lines[-1])
    if wrapper["rc"]:
        raise SystemExit(f"hnf {' '.join(args)} exited {wrapper['rc']}:\n{out.stderr[-2000:]}")
    report = json.loads("\n".join(lines[:-1]))
    return {"seconds": wrapper["seconds"], "peak_rss_mib": wrapper["maxrss"] / MIB, "report": report}


def client_block_cost(points: Path, work: Path, block: int) -> float:
    """Seconds for the client to read one block of points and write one block of outputs (HDF5)."""
    from hnf_cli.io.point_stream import open_points
    from hnf_cli.io.stream_outputs import stream_output

    with open_points(points) as src:
        blocks = max(1, min(8, src.n // block))
        started = time.perf_counter()
        with stream_output(work / "client.h5", blocks * block, attrs={}, force=True) as writer:
            for i in range(blocks):
                pts = src.read(i * block, (i + 1) * block)
                writer.write(i * block, {"points": pts, "normals": pts, "sdf": pts[:, 0]})
        return (time.perf_counter() - started) / blocks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/scale"))
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--parts", default="memory,throughput", help="comma list: memory, throughput (a part "
                        "left out keeps its figures from an earlier <out>.json)")
    args = parser.parse_args(argv)
    parts = set(args.parts.split(","))
    from hnf_cli.fields.checkpoint import load_checkpoint

    ckpt = load_checkpoint(args.checkpoint)
    center, scale = np.asarray(ckpt.center), float(ckpt.scale)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench-scale-"))
    work.mkdir(parents=True, exist_ok=True)
    small, large, through = (12, 16, 14) if args.quick else (16, 24, 20)
    block = 2**12 if args.quick else 2**16
    load_before = os.getloadavg()
    earlier = args.out.with_suffix(".json")
    result: dict = json.loads(earlier.read_text()) if earlier.exists() and parts != {"memory", "throughput"} else {}
    result.update({"checkpoint": str(args.checkpoint), "method": "fd h=2/128, --no-compile", "block": block,
                   "cpus": os.cpu_count()})
    if "memory" in parts:
        result["memory"] = _memory(args, work, center, scale, small, large, block)
        result["load_memory"] = [load_before, os.getloadavg()]
    if "throughput" in parts:
        before = os.getloadavg()
        result.update(_throughput(args, work, center, scale, through, block))
        result["load_throughput"] = [before, os.getloadavg()]
    write_report(args.out, result, _markdown(result))
    return 0


def _memory(args, work: Path, center, scale: float, small: int, large: int, block: int) -> dict:
    memory = {}
    for e in (small, large):
        pts = make_points(work / f"pts{e}.h5", 2**e, center, scale)
        run = run_hnf(["normals", str(args.checkpoint), "-p", str(pts), "-o", str(work / f"out{e}.h5"), *METHOD,
                       "--chunk", str(block)], threads=1)
        memory[f"2^{e}"] = {"queries": 2**e, "peak_rss_mib": run["peak_rss_mib"], "seconds": run["seconds"]}
    ratio = memory[f"2^{large}"]["peak_rss_mib"] / memory[f"2^{small}"]["peak_rss_mib"]
    return {**memory, "ratio": ratio, "target": 1.15, "met": ratio <= 1.15}


def _throughput(args, work: Path, center, scale: float, through: int, block: int) -> dict:
    result: dict = {}
    pts = make_points(work / f"pts{through}.h5", 2**through, center, scale)
    n = 2**through
    common = ["normals", str(args.checkpoint), "-p", str(pts), *METHOD, "--chunk", str(block)]
    single = run_hnf([*common, "-o", str(work / "t-local.h5")], threads=1)
    runs = {"one process": {"seconds": single["report"]["seconds"], "total_seconds": single["seconds"],
                            "queries_per_second": n / single["report"]["seconds"]}}
    outputs = {}
    for w in (1, 2):
        run = run_hnf([*common, "-o", str(work / f"t-w{w}.h5"), "--workers", str(w)], threads=1)
        eng = run["report"]["streamed"]
        runs[f"workers {w}"] = {"seconds": eng["wall_seconds"], "total_seconds": run["seconds"],
                                "queries_per_second": n / eng["wall_seconds"],
                                "task_seconds_mean": eng["task_seconds_mean"], "retried_blocks": eng["retried_blocks"]}
        outputs[w] = (work / f"t-w{w}.h5").read_bytes()
    speedup = runs["workers 2"]["queries_per_second"] / runs["workers 1"]["queries_per_second"]
    same = outputs[1] == outputs[2] == (work / "t-local.h5").read_bytes()
    result["throughput"] = {"queries": n, "runs": runs, "speedup_2_vs_1": speedup, "target": 1.7,
                            "met": speedup >= 1.7, "outputs_byte_identical": same}

    tiny_n, tiny_block = 2**14, 256
    tiny_pts = make_points(work / "pts-overhead.h5", tiny_n, center, scale)
    run = run_hnf(["normals", str(args.checkpoint), "-p", str(tiny_pts), "-o", str(work / "t-overhead.h5"), *METHOD,
                   "--chunk", str(tiny_block), "--workers", "1"], threads=1)
    eng = run["report"]["streamed"]
    tasks = tiny_n // tiny_block
    overhead = eng["wall_seconds"] / tasks - eng["task_seconds_mean"]
    result["overhead"] = {"tasks": tasks, "block": tiny_block, "wall_seconds": eng["wall_seconds"],
                          "task_seconds_mean": eng["task_seconds_mean"], "overhead_seconds_per_task": overhead}
    client = client_block_cost(pts, work, block)
    t_task = runs["workers 1"]["task_seconds_mean"]
    result["client_seconds_per_block"] = client
    model = {}
    blocks_1e9 = math.ceil(2**30 / block)
    for w in (1, 2, 8, 32, 128, 512):
        compute = math.ceil(blocks_1e9 / w) * (t_task + max(overhead, 0.0))
        seconds = max(compute, blocks_1e9 * client)
        model[str(w)] = {"seconds_2^30": seconds, "speedup": (blocks_1e9 * (t_task + max(overhead, 0.0))) / seconds,
                         "client_bound": blocks_1e9 * client >= compute}
    result["cluster_model"] = model
    return result


def _markdown(r: dict) -> str:
    if "memory" not in r or "throughput" not in r:
        return "# Scaling out\n\nRun both parts (--parts memory,throughput) for the report.\n" + json.dumps(r)
    m, t, o = r["memory"], r["throughput"], r["overhead"]
    sizes = [k for k in m if k.startswith("2^")]

    def load(pair: list) -> str:
        return " -> ".join(" / ".join(f"{x:.2f}" for x in avg) for avg in pair)

    lines = [
        "# Scaling out: streamed memory and Dask throughput (issue 19)",
        "",
        f"Field {r['checkpoint']}; operator {r['method']}; blocks of {r['block']} queries; {r['cpus']} CPUs; "
        f"load average (1 / 5 / 15 min, before -> after) memory part {load(r['load_memory'])}, throughput part "
        f"{load(r['load_throughput'])}; above ~2 the machine was shared and the speed figures need a quiet rerun.",
        "",
        "| measure | value | target | met |",
        "| --- | --- | --- | --- |",
        *(f"| peak RSS `hnf normals --points pts.h5`, {k} queries | {m[k]['peak_rss_mib']:.0f} MiB "
          f"({m[k]['seconds']:.0f} s) | | |" for k in sizes),
        f"| RSS ratio {sizes[1]} / {sizes[0]} | {m['ratio']:.3f}x | <= 1.15x | {'yes' if m['met'] else 'no'} |",
        *(f"| {name}, {t['queries']} queries | {v['queries_per_second']:.0f} queries/s ({v['seconds']:.1f} s; "
          f"{v['total_seconds']:.1f} s with start-up) | | |" for name, v in t["runs"].items()),
        f"| --workers 2 vs --workers 1 | {t['speedup_2_vs_1']:.2f}x | >= 1.7x | {'yes' if t['met'] else 'no'} |",
        f"| outputs of one process, workers 1 and 2 byte-identical | {t['outputs_byte_identical']} | True | "
        f"{'yes' if t['outputs_byte_identical'] else 'no'} |",
        f"| per-task overhead ({o['tasks']} tasks of {o['block']} queries) | "
        f"{1e3 * o['overhead_seconds_per_task']:.1f} ms (task compute {1e3 * o['task_seconds_mean']:.1f} ms) | | |",
        f"| client read + write per block of {r['block']} | {1e3 * r['client_seconds_per_block']:.1f} ms | | |",
        "",
        "Model of a cluster of W one-thread workers (M machines x cores) on 2^30 queries: "
        "T(W) = ceil(blocks / W) x (task + overhead), never below blocks x the client's cost per block "
        "(one client reads the points and writes the output in order).",
        "",
        "| W | hours | speedup | bound by |",
        "| --- | --- | --- | --- |",
        *(f"| {w} | {v['seconds_2^30'] / 3600:.2f} | {v['speedup']:.1f}x | "
          f"{'client I/O' if v['client_bound'] else 'compute'} |" for w, v in r["cluster_model"].items()),
        "",
        "Past the client bound, shard the job (`--shard I/N`, one client per shard, each writing its own "
        "file) and join with `hnf merge`.",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
