"""One prepared GPU check (``make bench-gpu``): field forward, training step, fine-tuning step and
normals at 2^20 points with ``--device cuda``, eager and compiled, timed with CUDA events.

Without CUDA it prints one line saying so, writes ``<out>.json`` with ``"skipped"`` and exits 0,
so ``make bench-gpu`` runs anywhere. The card's name goes into the report with every figure.

    python benchmarks/bench_gpu.py [--points 1048576] [--repeats 5] [--out benchmarks/results/gpu]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_report  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def cuda_ms(fn, repeats: int) -> float:
    """Median milliseconds of ``fn`` on the current CUDA stream (after one warm-up call)."""
    fn()
    torch.cuda.synchronize()
    times = []
    for _ in range(repeats):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def run(points: int, repeats: int) -> dict:
    from hnf_cli.fields.compiled import compile_field
    from hnf_cli.fields.config import FieldConfig
    from hnf_cli.fields.field import HybridField
    from hnf_cli.operators import autodiff_gradient, polyfit_gradient
    from hnf_cli.training.losses import gradient_matching_loss
    from hnf_cli.training.train import make_adam

    device = torch.device("cuda")
    torch.manual_seed(0)
    field = HybridField(FieldConfig()).to(device)
    x = torch.rand(points, 3, device=device) * 2 - 1
    y = x.norm(dim=-1) - 0.5
    g = torch.nn.functional.normalize(x, dim=-1)
    adam = make_adam(list(field.parameters()), 1e-3, device)
    compiled = compile_field(field, training=True)
    frozen = compile_field(field)

    def train_step(model):
        def step():
            loss = torch.mean((model(x) - y) ** 2)
            adam.zero_grad(set_to_none=True)
            loss.backward()
            adam.step()
        return step

    def finetune_step(model):
        def step():
            loss = gradient_matching_loss(model, x, y, g, 1.0)[0]
            adam.zero_grad(set_to_none=True)
            loss.backward()
            adam.step()
        return step

    rows = {}
    with torch.no_grad():
        rows["forward eager"] = cuda_ms(lambda: field(x), repeats)
        rows["forward compiled"] = cuda_ms(lambda: frozen(x), repeats)
    rows["training step eager"] = cuda_ms(train_step(field), repeats)
    rows["training step compiled"] = cuda_ms(train_step(compiled), repeats)
    rows["fine-tuning step eager"] = cuda_ms(finetune_step(field), repeats)
    rows["fine-tuning step compiled"] = cuda_ms(finetune_step(compiled), repeats)
    field.eval()
    rows["ad normals eager"] = cuda_ms(lambda: autodiff_gradient(field, x), repeats)
    rows["ad normals compiled"] = cuda_ms(lambda: autodiff_gradient(frozen, x), repeats)
    q = x[: points // 16]
    rows[f"polyfit normals k=64, {len(q)} queries, compiled"] = cuda_ms(
        lambda: polyfit_gradient(frozen, q, sigma=1e-2, k=64, sampler="shared", seed=0), repeats)
    return {"rows_ms": rows, "fallback": compiled.fallback_reason or frozen.fallback_reason}


def markdown(result: dict) -> str:
    meta = result["meta"]
    if meta.get("skipped"):
        return f"GPU check skipped: {meta['skipped']}"
    lines = [f"GPU check on {meta['device']} ({meta['date']}, torch {meta['torch']}), {meta['points']} points, "
             f"median of {meta['repeats']}", "", "| measurement | ms |", "|---|---|"]
    lines += [f"| {name} | {ms:.2f} |" for name, ms in result["rows_ms"].items()]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2**20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=RESULTS / "gpu")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    meta = {"date": time.strftime("%Y-%m-%d %H:%M"), "torch": torch.__version__, "points": args.points,
            "repeats": args.repeats}
    if not torch.cuda.is_available():
        meta["skipped"] = "no CUDA device on this machine (torch.cuda.is_available() is False)"
        write_report(args.out, {"meta": meta}, markdown({"meta": meta}))
        return
    meta["device"] = torch.cuda.get_device_name(0)
    result = {"meta": meta, **run(args.points, args.repeats)}
    write_report(args.out, result, markdown(result))


if __name__ == "__main__":
    main()
