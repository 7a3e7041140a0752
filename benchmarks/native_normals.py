"""Shared parts of the ``bench_native_*.py`` scripts (issue 41): fit a framework's SDF network to an
analytic shape, sample exact surface points, and compare ``hnf normals RUN -m METHOD`` with the
exact normals.

Each script keeps what is specific to its framework: building the network, its initialisation
and the run folder exactly as the framework's trainer writes it.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.common import THREADS_HELP, environment, write_report
from hnf_cli.evaluation.metrics import angle_errors_deg
from hnf_cli.geometry.shapes import Sphere, Torus, sample_shape_surface

ROOT = Path(__file__).resolve().parents[1]


def arguments(description: str, steps: int, name: str) -> argparse.ArgumentParser:
    """The options every script takes: ``--seed``, ``--steps`` (default ``steps``), ``--points``,
    ``--threads`` and ``--out`` (default ``benchmarks/results/<name>``, no suffix)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=steps, help="Adam steps of the fit")
    parser.add_argument("--points", type=int, default=2000, help="surface points evaluated")
    parser.add_argument("--threads", type=int, default=None, help=THREADS_HELP)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / name)
    return parser


def command_line() -> str:
    """How the script was run, for the report: ``python benchmarks/NAME.py ARGS``."""
    return f"python benchmarks/{Path(sys.argv[0]).name} " + " ".join(sys.argv[1:])


def parse(parser: argparse.ArgumentParser) -> argparse.Namespace:
    """The command line's options, with ``--threads`` applied to torch and the global seed set."""
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    return args


@dataclass(frozen=True)
class FitSettings:
    """Adam on values only (as a volume-rendering fit sees no exact normals), the learning rate
    decaying from ``lr`` to ``lr / 10`` over ``steps``; each step draws 4096 points uniform in
    [-1, 1]^3 and ``near_points`` within ~0.02 of the surface."""

    steps: int
    lr: float
    near_points: int = 4096
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8


def fit_to_shape(network: torch.nn.Module, shape: Sphere | Torus, generator: torch.Generator,
                 settings: FitSettings) -> torch.nn.Module:
    """Fit ``network`` (x (N, 3) float32 -> SDF (N,), already initialised) to ``shape``'s SDF with an
    L1 loss; returns it in eval mode. ``generator`` draws the samples (continuing its stream)."""
    optimizer = torch.optim.Adam(network.parameters(), lr=settings.lr, betas=settings.betas, eps=settings.eps)
    near = settings.near_points
    for step in range(settings.steps):
        x = torch.rand(4096, 3, generator=generator) * 2 - 1
        close = sample_shape_surface(shape, near, generator) + 0.02 * torch.randn(near, 3, generator=generator)
        x = torch.cat([x, close.float()])
        loss = (network(x) - shape.sdf(x)).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        for group in optimizer.param_groups:
            group["lr"] = settings.lr * (0.1 ** (step / max(settings.steps - 1, 1)))
    return network.eval()


def surface_points(shape: Sphere | Torus, count: int, generator: torch.Generator) -> tuple[torch.Tensor, np.ndarray]:
    """``count`` exact surface points (float64 (count, 3), model frame) and their unit normals (numpy)."""
    points = sample_shape_surface(shape, count, generator).double()
    return points, shape.normals(points).numpy()


@dataclass
class MethodErrors:
    """One method's normals against the exact ones: angle errors (deg, (N,)), the SDF ``hnf`` wrote
    at the points (run frame, (N,)) and the output file's attributes (its settings)."""

    errors: np.ndarray
    sdf: np.ndarray | None
    attrs: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, float]:
        """Mean, median and 95th percentile of the angle errors (deg)."""
        return {"mean_deg": float(self.errors.mean()), "median_deg": float(np.median(self.errors)),
                "p95_deg": float(np.percentile(self.errors, 95))}


def normal_errors(run: Path, points: np.ndarray, exact: np.ndarray, methods: tuple[str, ...], folder: Path,
                  seed: int | None = None) -> dict[str, MethodErrors]:
    """Run ``hnf normals RUN -m METHOD`` (in-process) at ``points`` ((N, 3), the run's input frame,
    saved to ``folder``) for each method and compare with ``exact`` ((N, 3) unit normals; the
    frames differ by no rotation). ``seed`` is passed as ``--seed`` when given."""
    import h5py

    from hnf_cli.cli import main as hnf

    points_file = folder / "surface.npy"
    np.save(points_file, points)
    results = {}
    for method in methods:
        out = folder / f"{method}.h5"
        argv = ["normals", str(run), "--points", str(points_file), "-m", method, "-o", str(out), "-q", "--no-compile"]
        try:
            code = hnf(argv + ([] if seed is None else ["--seed", str(seed)]))
        except SystemExit as exc:
            code = exc.code
        if code:
            raise SystemExit(f"hnf normals -m {method} failed ({code})")
        with h5py.File(out) as f:
            results[method] = MethodErrors(
                errors=angle_errors_deg(f["normals"][:], exact), sdf=f["sdf"][:] if "sdf" in f else None,
                attrs={k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()})
    return results


def method_table(results: dict[str, MethodErrors]) -> list[str]:
    """The Markdown table ``| method | mean (deg) | median (deg) | p95 (deg) |``, one row a method."""
    rows = [f"| {method} | {r.errors.mean():.3f} | {np.median(r.errors):.3f} | {np.percentile(r.errors, 95):.3f} |"
            for method, r in results.items()]
    return ["| method | mean (deg) | median (deg) | p95 (deg) |", "|---|---|---|---|", *rows]


def method_results(results: dict[str, MethodErrors]) -> dict[str, dict[str, Any]]:
    """Each method's summary with its settings (the output file's attributes, cut to 200 characters)."""
    return {method: {**r.summary(), "settings": {k: str(v)[:200] for k, v in r.attrs.items()}}
            for method, r in results.items()}


def native_settings(run: Path) -> tuple[Any, float]:
    """The run's own normal rule as hnf reads it (``field.native_gradient()``) and its finest grid cell."""
    from hnf_cli.interop.sources import load_source

    source_field = load_source(run).field
    return source_field.native_gradient(), source_field.finest_cell()


def write_results(out: Path, meta: dict[str, Any], results: dict[str, MethodErrors], native: Any,
                  finest_cell: float, caption: str) -> None:
    """``<out>.json`` (``meta`` after the environment, each method's summary and settings, the native
    rule, the finest cell) and ``<out>.md`` (``caption``, :func:`method_table`, the command)."""
    command = command_line()
    result = {"meta": {**environment(), **meta, "command": command}, "methods": method_results(results),
              "native": native.to_dict(), "finest_cell": finest_cell}
    write_report(out, result, "\n".join([caption, "", *method_table(results), "", f"`{command}`"]))
