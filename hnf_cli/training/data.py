"""Turn a training source (a mesh file or an analytic shape) into an SDF pool."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hnf_cli.errors import HnfUsageError
from hnf_cli.fields.checkpoint import file_sha256
from hnf_cli.geometry.mesh import load_mesh, normalization_transform
from hnf_cli.geometry.sdf_samples import SdfPool, mesh_pool, shape_pool
from hnf_cli.geometry.shapes import make_shape


@dataclass
class TrainingSource:
    """An SDF pool in the normalised frame plus the transform back to the source frame."""

    pool: SdfPool
    center: list[float]
    scale: float
    source: dict[str, Any]
    shape: Any = None  # the analytic shape, when there is one


def prepare_source(mesh: str | Path | None, shape: str | None, *, pool_size: int, holdout: int,
                   seed: int, dim: int = 3) -> TrainingSource:
    """Load/check the mesh or build the analytic shape and compute its training pool.

    Analytic shapes are defined directly in the normalised frame (identity transform).
    """
    if (mesh is None) == (shape is None):
        raise HnfUsageError("give either a MESH file or --shape sphere|torus (exactly one)")
    if shape is not None:
        if shape == "torus" and dim != 3:
            raise HnfUsageError("the torus is a 3D shape; use --shape sphere with --dim 2")
        analytic = make_shape(shape)
        pool = shape_pool(analytic, pool_size, holdout, seed, dim=dim)
        return TrainingSource(pool, [0.0] * dim, 1.0,
                              {"kind": "analytic", "shape": shape, "params": analytic.params()}, analytic)
    if dim != 3:
        raise HnfUsageError("meshes are 3D; drop --dim or use --shape sphere for a 2D field")
    loaded = load_mesh(mesh)
    center, scale = normalization_transform(loaded.vertices)
    pool = mesh_pool(loaded, center, scale, pool_size, holdout, seed)
    source = {"kind": "mesh", "path": str(Path(mesh).resolve()), "sha256": file_sha256(mesh),
              "vertices": int(len(loaded.vertices)), "faces": int(len(loaded.faces))}
    return TrainingSource(pool, [float(c) for c in np.asarray(center)], float(scale), source)


def analytic_normal_error(field: torch.nn.Module, shape: Any, count: int = 4096, seed: int = 12345,
                          dim: int = 3) -> dict[str, float]:
    """Autodiff normal error of ``field`` on exact surface points of an analytic ``shape``.

    Returns the mean angle (degrees) and the percentage of points within 1 and 2 degrees.
    """
    from hnf_cli.evaluation.metrics import normal_metrics
    from hnf_cli.geometry.shapes import sample_shape_surface

    device = next(field.parameters()).device
    gen = torch.Generator().manual_seed(seed)
    points = sample_shape_surface(shape, count, gen, dim=dim).float()
    exact = shape.normals(points.double()).float()
    x = points.to(device).requires_grad_(True)
    (grad,) = torch.autograd.grad(field(x).sum(), x)
    metrics = normal_metrics(grad.detach().double().cpu().numpy(), exact.double().numpy())
    return {"ad_normal_angle_deg": metrics["ang_deg"], "ad_aa1": metrics["aa1"], "ad_aa2": metrics["aa2"]}
