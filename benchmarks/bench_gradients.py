"""Steps that differentiate the field: fine-tuning, eikonal training, GAD; and hnf's encoding
against a pure-PyTorch batched hash encoding (all levels at once), side by side in one process.

Every row times a reference and hnf alternately (a load spike hits both) at ``--points``
points of the default 16 x 2 x 2^19 ngp field and its 64 x 2 MLP, and reports median times
and the median of per-round ratios (reference / hnf):

- fine-tuning step (gradient matching) and eikonal step (SDF MSE + 1e-3 eikonal) against
  their straightforward reference (``reference_field.py``: autograd double backward, plain
  Adam), hnf eager and ``--compile``, and the old hnf path (double backward through the hnf
  field) as "before";
- against :class:`BatchedHashField` (written here: every level in one batched op, floor /
  floor + 1 corners, modulo hash, 8 corners weighted by products of per-axis weights, the same
  grid and MLP, one fused Adam for both): forward, training step, eikonal step (the batched
  encoding by double backward, hnf through ``value_and_gradient``);
- hnf's compiled forward against a gather floor: the same 16 levels x 8 corners, random
  8-byte rows of a 2^19-row table per level, nothing else;
- GAD (k samples per query): today's eager GAD (autograd per sample) against GAD through
  ``value_and_gradient``, eager and compiled, with the largest difference of the results;
- before / after: the eager forward and GAD with the encoding as it was at ``--before``
  (default 8da42b7, before the axis-major corners and the MLP's reverse sweep; its
  ``encodings.py`` is read with ``git show`` and run on the same tables and MLP), so that
  the issue's "today's GAD" is timed in the same process as the new one.

Run with ``OMP_NUM_THREADS=1`` (the Makefile target sets it); writes ``<out>.json`` /
``<out>.md`` with the load average at start and end.

    OMP_NUM_THREADS=1 python benchmarks/bench_gradients.py [--points 16384] [--repeats 5] [--quick]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import time
import warnings
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_report  # noqa: E402
from reference_field import ReferenceField  # noqa: E402

from hnf_cli.fields.compiled import compile_field  # noqa: E402
from hnf_cli.fields.config import FieldConfig  # noqa: E402
from hnf_cli.fields.encodings import HASH_PRIMES, grid_tables  # noqa: E402
from hnf_cli.fields.field import HybridField  # noqa: E402
from hnf_cli.operators import gaussian_autodiff_gradient  # noqa: E402
from hnf_cli.training.losses import eikonal_term, gradient_matching_loss, values_and_gradient  # noqa: E402
from hnf_cli.training.train import make_adam  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
EIKONAL_WEIGHT = 1e-3


class BatchedHashField(nn.Module):
    """A pure-PyTorch hash-grid field in the style of the no-CUDA fallbacks (nerfstudio's):
    one table for all levels, every level in one batched op, the 8 corners spelled out.

    Same function as :class:`~hnf_cli.fields.field.HybridField` for the same weights (levels
    small enough are indexed densely, as in hnf; checked before timing)."""

    def __init__(self, config: FieldConfig):
        super().__init__()
        res = torch.tensor(config.resolutions(), dtype=torch.float32)
        tables = grid_tables(config)
        rows = [r for r, _ in tables]
        self.register_buffer("res", res)
        self.register_buffer("offsets", torch.tensor([0] + rows[:-1]).cumsum(0))
        self.register_buffer("hashed", torch.tensor([h for _, h in tables]))
        self.register_buffer("size", torch.tensor(rows))
        self.table = nn.Parameter(torch.zeros(sum(rows), config.features))
        width, layers = config.encoding_width, []
        for _ in range(config.layers):
            layers += [nn.Linear(width, config.hidden), nn.ReLU()]
            width = config.hidden
        self.mlp = nn.Sequential(*layers, nn.Linear(width, config.out_dim))

    def _index(self, x: torch.Tensor, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        hashed = (x * HASH_PRIMES[0]) ^ (y * HASH_PRIMES[1]) ^ (z * HASH_PRIMES[2])
        stride = (self.res + 1).long()
        dense = x + y * stride + z * stride * stride
        return torch.where(self.hashed, hashed % self.size, dense) + self.offsets

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        scaled = (points[:, None, :] + 1) * 0.5 * self.res[None, :, None]  # (N, L, 3)
        floor = torch.floor(scaled).clamp(min=0)
        floor = torch.minimum(floor, (self.res - 1)[None, :, None])
        ceil = floor + 1
        offset = scaled - floor
        f, c = floor.long(), ceil.long()
        fx, fy, fz, cx, cy, cz = f[..., 0], f[..., 1], f[..., 2], c[..., 0], c[..., 1], c[..., 2]
        ox, oy, oz = offset[..., 0:1], offset[..., 1:2], offset[..., 2:3]
        feats = (self.table[self._index(fx, fy, fz)] * (1 - ox) * (1 - oy) * (1 - oz)
                 + self.table[self._index(cx, fy, fz)] * ox * (1 - oy) * (1 - oz)
                 + self.table[self._index(fx, cy, fz)] * (1 - ox) * oy * (1 - oz)
                 + self.table[self._index(cx, cy, fz)] * ox * oy * (1 - oz)
                 + self.table[self._index(fx, fy, cz)] * (1 - ox) * (1 - oy) * oz
                 + self.table[self._index(cx, fy, cz)] * ox * (1 - oy) * oz
                 + self.table[self._index(fx, cy, cz)] * (1 - ox) * oy * oz
                 + self.table[self._index(cx, cy, cz)] * ox * oy * oz)  # (N, L, F)
        return self.mlp(feats.reshape(len(points), -1)).squeeze(-1)

    def load_from(self, field: HybridField) -> BatchedHashField:
        with torch.no_grad():
            self.table.copy_(torch.cat([t.detach() for t in field.encoding.parameters()]))
        self.mlp.load_state_dict(field.mlp.state_dict())
        return self


class EncodingAt(nn.Module):
    """The field's forward with the interpolation of another commit's ``encodings.py`` (same
    tables, same MLP): the "before" of a before/after row. None where git cannot show it."""

    def __init__(self, field: HybridField, module):
        super().__init__()
        self.field, self.old = field, module

    @staticmethod
    def load(field: HybridField, commit: str) -> EncodingAt | None:
        root = Path(__file__).resolve().parent.parent
        try:
            source = subprocess.run(["git", "-C", str(root), "show", f"{commit}:hnf_cli/fields/encodings.py"],
                                    capture_output=True, text=True, check=True, timeout=60).stdout
        except (OSError, subprocess.SubprocessError):
            return None
        spec = importlib.util.spec_from_loader(f"encodings_at_{commit}", loader=None)
        module = importlib.util.module_from_spec(spec)
        exec(compile(source, f"{commit}:encodings.py", "exec"), module.__dict__)  # noqa: S102 - this repo's own history
        return EncodingAt(field, module)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        grid = self.field.encoding
        feats = [self.old.interpolate_grid(table, points, res, size)
                 for table, res, size in zip(grid.tables, grid.resolutions, grid.table_sizes)]
        return self.field.mlp(torch.cat(feats, dim=-1)).squeeze(-1)


def _once(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def timed_pair(reference, ours, repeats: int) -> dict:
    """Median times (ms) of ``reference`` and ``ours`` run alternately, and the median ratio."""
    reference(), ours()  # warm-up
    ref_t, our_t = [], []
    for _ in range(repeats):
        ref_t.append(_once(reference))
        our_t.append(_once(ours))
    return {"reference_ms": 1e3 * statistics.median(ref_t), "ours_ms": 1e3 * statistics.median(our_t),
            "ratio": statistics.median(r / o for r, o in zip(ref_t, our_t))}


def _double_backward(model, x):
    xg = x.detach().requires_grad_(True)
    out = model(xg).reshape(-1)
    (grad,) = torch.autograd.grad(out.sum(), xg, create_graph=True)
    return out, grad


def step_fn(loss_fn, optimizer):
    def step():
        loss = loss_fn()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return step


def finetune_loss(model, x, y, g, closed_form: bool):
    if closed_form:
        return lambda: gradient_matching_loss(model, x, y, g, 1.0)[0]

    def loss():
        out, grad = _double_backward(model, x)
        return torch.mean((out - y) ** 2) + torch.mean(((grad - g) ** 2).sum(-1))
    return loss


def eikonal_loss_fn(model, x, y, closed_form: bool):
    def loss():
        out, grad = values_and_gradient(model, x) if closed_form else _double_backward(model, x)
        return torch.mean((out - y) ** 2) + EIKONAL_WEIGHT * eikonal_term(grad)
    return loss


def mse_loss_fn(model, x, y):
    return lambda: torch.mean((model(x).reshape(-1) - y) ** 2)


def gather_floor(config: FieldConfig, n: int):
    """16 levels x 8 random 8-byte rows per point from a table of 2^log2 rows: the memory
    traffic of the encoding's lookups and nothing else."""
    rows = 2**config.log2_table_size
    table = torch.randn(rows, dtype=torch.complex64)
    index = [torch.randint(rows, (n * 8,)) for _ in range(config.levels)]
    return lambda: [table.index_select(0, i) for i in index]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2**14)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--gad-queries", type=int, default=1024)
    parser.add_argument("--gad-k", type=int, default=64)
    parser.add_argument("--out", type=Path, default=RESULTS / "gradients")
    parser.add_argument("--before", default="8da42b7", help="commit whose encoding the before/after rows time")
    parser.add_argument("--quick", action="store_true", help="label as a smoke run")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    load_start = os.getloadavg()
    torch.manual_seed(0)
    config = FieldConfig()
    n, reps = args.points, args.repeats
    ours = HybridField(config)
    with torch.no_grad():
        for t in ours.encoding.parameters():
            t.uniform_(-1e-2, 1e-2)  # trained-like feature magnitudes, so every term is exercised
    ref = ReferenceField(config).load_from(ours)
    batched = BatchedHashField(config).load_from(ours)
    x = torch.rand(n, 3) * 2 - 1
    y = x.norm(dim=-1) - 0.5
    g = torch.nn.functional.normalize(x, dim=-1)
    with torch.no_grad():
        agree = {"reference": float((ref(x) - ours(x)).abs().max()),
                 "batched": float((batched(x) - ours(x)).abs().max())}
    assert max(agree.values()) < 1e-5, f"the fields disagree: {agree}"
    cpu = torch.device("cpu")
    ref_adam = torch.optim.Adam(ref.parameters(), lr=1e-3, betas=(0.9, 0.99), eps=1e-15, foreach=False)
    our_adam = make_adam(list(ours.parameters()), 1e-3, cpu)
    batched_adam = make_adam(list(batched.parameters()), 1e-3, cpu)
    compiled = compile_field(ours, training=True)
    rows: dict[str, dict] = {}

    def row(name, reference, hnf):
        print(name, file=sys.stderr)
        rows[name] = timed_pair(reference, hnf, reps)

    # one-off compilations, timed once (not in the rows)
    compile_seconds = _once(step_fn(finetune_loss(compiled, x, y, g, True), our_adam))
    compile_seconds += _once(step_fn(eikonal_loss_fn(compiled, x, y, True), our_adam))

    ref_ft = step_fn(finetune_loss(ref, x, y, g, False), ref_adam)
    row("finetune: reference vs hnf eager", ref_ft, step_fn(finetune_loss(ours, x, y, g, True), our_adam))
    row("finetune: reference vs hnf compiled", ref_ft, step_fn(finetune_loss(compiled, x, y, g, True), our_adam))
    row("finetune: hnf before (double backward) vs after (eager)",
        step_fn(finetune_loss(ours, x, y, g, False), our_adam), step_fn(finetune_loss(ours, x, y, g, True), our_adam))
    ref_eik = step_fn(eikonal_loss_fn(ref, x, y, False), ref_adam)
    row("eikonal: reference vs hnf eager", ref_eik, step_fn(eikonal_loss_fn(ours, x, y, True), our_adam))
    row("eikonal: reference vs hnf compiled", ref_eik, step_fn(eikonal_loss_fn(compiled, x, y, True), our_adam))
    row("eikonal: hnf before (double backward) vs after (eager)",
        step_fn(eikonal_loss_fn(ours, x, y, False), our_adam), step_fn(eikonal_loss_fn(ours, x, y, True), our_adam))
    with torch.no_grad():
        row("batched: forward", lambda: batched(x), lambda: ours(x))
    row("batched: training step", step_fn(mse_loss_fn(batched, x, y), batched_adam),
        step_fn(mse_loss_fn(ours, x, y), our_adam))
    row("batched: eikonal step", step_fn(eikonal_loss_fn(batched, x, y, False), batched_adam),
        step_fn(eikonal_loss_fn(ours, x, y, True), our_adam))
    frozen = compile_field(HybridField(config).eval().requires_grad_(False))
    frozen.field.load_state_dict(ours.state_dict())
    with torch.no_grad():
        frozen(x)  # compiles
        row("gather floor vs hnf compiled forward", gather_floor(config, n), lambda: frozen(x))

    q = x[:args.gad_queries].clone()
    field_m = frozen.field

    def gad(field):
        return lambda: gaussian_autodiff_gradient(field, q, sigma=1e-2, k=args.gad_k, seed=0)
    today = gad(lambda p: field_m(p))  # a plain callable: autograd per sample, as GAD ran before
    base = today()
    diffs = {"eager": float((gad(field_m)() - base).abs().max()), "compiled": float((gad(frozen)() - base).abs().max())}
    row("GAD: before (autograd) vs value_and_gradient eager", today, gad(field_m))
    row("GAD: before (autograd) vs value_and_gradient compiled", today, gad(frozen))
    before = EncodingAt.load(field_m, args.before)
    if before is not None:
        with torch.no_grad():
            diffs["before_forward"] = float((before(x) - field_m(x)).abs().max())
            row(f"before/after: eager forward, encoding at {args.before} vs now", lambda: before(x), lambda: field_m(x))
        at_issue = gad(lambda p: before(p))
        diffs["before_gad"] = float((at_issue() - base).abs().max())
        row(f"before/after: GAD at {args.before} (autograd) vs now, eager", at_issue, gad(field_m))
        row(f"before/after: GAD at {args.before} (autograd) vs now, compiled", at_issue, gad(frozen))

    meta = {"date": time.strftime("%Y-%m-%d %H:%M"), "torch": torch.__version__, "threads": torch.get_num_threads(),
            "points": n, "repeats": reps, "quick": args.quick, "load_average_start": [round(v, 2) for v in load_start],
            "load_average_end": [round(v, 2) for v in os.getloadavg()], "compile_seconds": compile_seconds,
            "compiled_fallback": compiled.fallback_reason, "gad_queries": len(q), "gad_k": args.gad_k,
            "max_abs_diff_fields": agree, "gad_max_abs_diff": diffs}
    result = {"meta": meta, "rows": rows}
    write_report(args.out, result, markdown(result))


def markdown(result: dict) -> str:
    meta = result["meta"]
    lines = [f"Differentiating steps at {meta['points']} points, default ngp field, {meta['threads']} thread(s), "
             f"torch {meta['torch']} ({meta['date']}; load average {meta['load_average_start']} at start, "
             f"{meta['load_average_end']} at end)" + (" [smoke run]" if meta["quick"] else ""), "",
             "| comparison | reference ms | hnf ms | reference / hnf |", "|---|---|---|---|"]
    for name, r in result["rows"].items():
        lines.append(f"| {name} | {r['reference_ms']:.1f} | {r['ours_ms']:.1f} | {r['ratio']:.2f}x |")
    lines += ["", f"Median of {meta['repeats']} interleaved rounds. One-off compilation "
              f"{meta['compile_seconds']:.0f} s (not timed). 'gather floor': the ratio is floor / compiled "
              "(1 = at the floor). GAD: "
              f"{meta['gad_queries']} queries x k = {meta['gad_k']}; largest difference to autograd's result "
              f"{meta['gad_max_abs_diff']['eager']:.1e} (eager), "
              f"{meta['gad_max_abs_diff']['compiled']:.1e} (compiled)"
              + (f"; before/after: forward {meta['gad_max_abs_diff']['before_forward']:.1e}, GAD "
                 f"{meta['gad_max_abs_diff']['before_gad']:.1e}." if "before_gad" in meta["gad_max_abs_diff"] else ".")]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
