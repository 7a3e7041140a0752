"""Field speed: evaluations/s, training steps/s and fine-tuning (gradient-matching) steps/s
of hnf's fields against a reference.

Both run in the same process, interleaved, on the same points; figures are medians of
repeated timings and ratios ours/reference. Writes benchmarks/results/fields.{json,md}.

    python benchmarks/bench_fields.py [--points 16384] [--repeats 5] [--archs ngp,dense,triplane]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reference_field import ReferenceField  # noqa: E402

from hnf_cli.fields.compiled import compile_field  # noqa: E402
from hnf_cli.fields.config import FieldConfig  # noqa: E402
from hnf_cli.fields.field import HybridField  # noqa: E402
from hnf_cli.training.losses import gradient_matching_loss  # noqa: E402
from hnf_cli.training.train import make_adam  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def _once(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def timed_pair(reference, ours, repeats: int) -> tuple[float, float, float]:
    """Median times of ``reference`` and ``ours``, run alternately so that a load spike on
    this shared machine hits both, and the median of the per-round ratios."""
    reference(), ours()  # warm-up
    ref_t, our_t = [], []
    for _ in range(repeats):
        ref_t.append(_once(reference))
        our_t.append(_once(ours))
    ratio = statistics.median(r / o for r, o in zip(ref_t, our_t))
    return statistics.median(ref_t), statistics.median(our_t), ratio


def train_step_fn(model, optimizer, x, y):
    def step():
        loss = torch.mean((model(x) - y) ** 2)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return step


def reference_finetune_step_fn(model, optimizer, x, y, g):
    """The straightforward fine-tuning step: value + AD gradient through create_graph."""
    def step():
        xg = x.detach().requires_grad_(True)
        out = model(xg).reshape(-1)
        grad, = torch.autograd.grad(out.sum(), xg, create_graph=True)
        loss = torch.mean((out - y) ** 2) + torch.mean(((grad - g) ** 2).sum(-1))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return step


def finetune_step_fn(model, optimizer, x, y, g):
    """hnf's fine-tuning step (:func:`~hnf_cli.training.losses.gradient_matching_loss`)."""
    def step():
        loss, _, _ = gradient_matching_loss(model, x, y, g, 1.0)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return step


def bench_arch(arch: str, n: int, repeats: int) -> dict:
    torch.manual_seed(0)
    config = FieldConfig.preset(arch)
    ours = HybridField(config)
    ref = ReferenceField(config).load_from(ours)
    x = torch.rand(n, 3) * 2 - 1
    y = x.norm(dim=-1) - 0.5
    with torch.no_grad():
        diff = (ours(x) - ref(x)).abs().max().item()
    assert diff < 1e-5, f"reference and hnf fields disagree by {diff}"
    with torch.no_grad():
        t_ref_eval, t_eval, eval_ratio = timed_pair(lambda: ref(x), lambda: ours(x), repeats)
    ref_opt = torch.optim.Adam(ref.parameters(), lr=1e-3, betas=(0.9, 0.99), eps=1e-15, foreach=False)
    our_opt = make_adam(list(ours.parameters()), 1e-3, torch.device("cpu"))
    t_ref_step, t_step, step_ratio = timed_pair(train_step_fn(ref, ref_opt, x, y),
                                                train_step_fn(ours, our_opt, x, y), repeats)
    compiled = compile_field(ours, training=True)  # `hnf train --compile`; the warm-up call compiles
    compile_seconds = _once(train_step_fn(compiled, our_opt, x, y))
    t_ref_cstep, t_cstep, cstep_ratio = timed_pair(train_step_fn(ref, ref_opt, x, y),
                                                   train_step_fn(compiled, our_opt, x, y), repeats)
    g = torch.nn.functional.normalize(x, dim=-1)
    t_ref_ft, t_ft, ft_ratio = timed_pair(reference_finetune_step_fn(ref, ref_opt, x, y, g),
                                          finetune_step_fn(ours, our_opt, x, y, g), repeats)
    return {
        "arch": arch, "points": n, "parameters": sum(p.numel() for p in ours.parameters()),
        "eval_per_s": n / t_eval, "ref_eval_per_s": n / t_ref_eval, "eval_ratio": eval_ratio,
        "steps_per_s": 1 / t_step, "ref_steps_per_s": 1 / t_ref_step, "step_ratio": step_ratio,
        "ft_steps_per_s": 1 / t_ft, "ref_ft_steps_per_s": 1 / t_ref_ft, "ft_ratio": ft_ratio,
        "compiled_steps_per_s": 1 / t_cstep, "compiled_ref_steps_per_s": 1 / t_ref_cstep,
        "compiled_step_ratio": cstep_ratio, "compile_seconds": compile_seconds,
        "compiled_fallback": compiled.fallback_reason,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2**14)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--archs", default="ngp,dense,triplane")
    args = parser.parse_args()
    rows = [bench_arch(a, args.points, args.repeats) for a in args.archs.split(",")]
    meta = {"torch": torch.__version__, "threads": torch.get_num_threads(), "machine": platform.processor()
            or platform.machine(), "date": time.strftime("%Y-%m-%d %H:%M")}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "fields.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = [f"Fields at {args.points} points, {meta['threads']} threads, torch {meta['torch']} ({meta['date']})", "",
             "| arch | evals/s | reference | ratio | train steps/s | reference | ratio "
             "| train --compile steps/s | reference | ratio | fine-tune steps/s | reference | ratio |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['arch']} | {r['eval_per_s']:.3g} | {r['ref_eval_per_s']:.3g} | {r['eval_ratio']:.2f}x "
                     f"| {r['steps_per_s']:.2f} | {r['ref_steps_per_s']:.2f} | {r['step_ratio']:.2f}x "
                     f"| {r['compiled_steps_per_s']:.2f} | {r['compiled_ref_steps_per_s']:.2f} "
                     f"| {r['compiled_step_ratio']:.2f}x "
                     f"| {r['ft_steps_per_s']:.2f} | {r['ref_ft_steps_per_s']:.2f} | {r['ft_ratio']:.2f}x |")
    lines += ["", "Ratios: reference time / hnf time, median over interleaved rounds. 'train --compile': hnf's "
              "step through torch.compile (one-off compilation "
              + ", ".join(f"{r['arch']} {r['compile_seconds']:.0f} s" for r in rows) + ", not timed); the "
              "fine-tuning step is hnf's eager one (closed-form gradient, first-order backward; compiled in "
              "bench-gradients)."]
    table = "\n".join(lines)
    (RESULTS / "fields.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main()
