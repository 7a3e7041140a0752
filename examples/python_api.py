"""The Python API in a few lines: a field, the operators, and the exact answer.

    .venv/bin/python examples/python_api.py [CHECKPOINT]

Without a checkpoint it uses an analytic SDF (any callable works as a field).
"""

from __future__ import annotations

import sys

import torch

from hnf_cli import load_checkpoint
from hnf_cli.geometry.shapes import Torus
from hnf_cli.operators import autodiff_gradient, mean_curvature, polyfit_gradient, polyfit_hessian


def main() -> None:
    torus = Torus()
    if len(sys.argv) > 1:
        field = load_checkpoint(sys.argv[1]).field  # normalised frame, like sigma
    else:
        field = torus.sdf
    gen = torch.Generator().manual_seed(0)
    points = torus.project(torch.rand(1000, 3, generator=gen, dtype=torch.float64) * 2 - 1).float()
    exact = torus.normals(points.double())

    def angle(g: torch.Tensor) -> float:
        cos = torch.nn.functional.cosine_similarity(g.double(), exact, dim=-1).clamp(-1, 1)
        return float(torch.rad2deg(torch.acos(cos)).mean())

    print(f"autodiff normals:        {angle(autodiff_gradient(field, points)):.3f} deg")
    print(f"polynomial-fit normals:  {angle(polyfit_gradient(field, points, sigma=1e-2, k=256, seed=0)):.3f} deg")
    d = polyfit_hessian(field, points, sigma=2e-2, k=256, sampler="sobol", seed=0)
    rel = (mean_curvature(d.gradient, d.hessian).double() - torus.mean_curvature(points.double())).abs()
    print(f"mean curvature, mean |error| (1/length): {float(rel.mean()):.4f}")


if __name__ == "__main__":
    main()
