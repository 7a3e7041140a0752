"""Training pools of (point, signed distance) samples, computed once per run.

Mix per DESIGN.md section 3 (the authors' sampling): 1/2 exactly on the surface
(sdf = 0), 3/8 on the surface plus N(0, 0.01^2) noise, 1/8 uniform in the cube.
Signed distance of a mesh comes from point-cloud-utils (fast winding numbers), which
measured 4.6x faster than libigl on the bunny; analytic shapes use their exact SDF.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from hnf_cli.geometry.mesh import Mesh, sample_surface
from hnf_cli.geometry.shapes import Sphere, Torus, sample_shape_surface

NEAR_SURFACE_STD = 0.01  # normalised units


@dataclass
class SdfPool:
    """Samples in the normalised frame: points (P, m) float32 and their SDF (P,)."""

    points: torch.Tensor
    sdf: torch.Tensor
    holdout_points: torch.Tensor
    holdout_sdf: torch.Tensor

    def to(self, device: str | torch.device) -> SdfPool:
        return SdfPool(*(t.to(device) for t in (self.points, self.sdf, self.holdout_points, self.holdout_sdf)))


def mix_counts(size: int) -> tuple[int, int, int]:
    """Counts (on surface, near surface, uniform) for a pool of ``size`` samples."""
    on = size // 2
    near = (3 * size) // 8
    return on, near, size - on - near


def mesh_signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed distance (negative inside) of ``points`` (N, 3) to a watertight mesh."""
    import point_cloud_utils as pcu

    sdf, _, _ = pcu.signed_distance_to_mesh(np.ascontiguousarray(points, dtype=np.float64),
                                            np.ascontiguousarray(vertices, dtype=np.float64),
                                            np.ascontiguousarray(faces, dtype=np.int32))
    return np.asarray(sdf, dtype=np.float64)


def mesh_pool(mesh: Mesh, center: np.ndarray, scale: float, size: int, holdout: int, seed: int) -> SdfPool:
    """Pool for a mesh; the mesh is first mapped to the normalised frame."""
    rng = np.random.default_rng(seed + 1)
    normalized = Mesh((mesh.vertices - center) * scale, mesh.faces)
    on, near, uniform = mix_counts(size)
    surface, _, _ = sample_surface(normalized.vertices, normalized.faces, on + near + holdout, seed=seed)
    near_pts = surface[on:on + near] + rng.normal(0, NEAR_SURFACE_STD, (near, 3))
    uni_pts = rng.uniform(-1, 1, (uniform, 3))
    held = surface[on + near:] + rng.normal(0, NEAR_SURFACE_STD, (holdout, 3))
    queries = np.concatenate([near_pts, uni_pts, held])
    sdf = mesh_signed_distance(normalized.vertices, normalized.faces, queries)
    points = np.concatenate([surface[:on], near_pts, uni_pts])
    values = np.concatenate([np.zeros(on), sdf[:near + uniform]])
    return SdfPool(torch.from_numpy(points).float(), torch.from_numpy(values).float(),
                   torch.from_numpy(held).float(), torch.from_numpy(sdf[near + uniform:]).float())


def shape_pool(shape: Sphere | Torus, size: int, holdout: int, seed: int, dim: int = 3) -> SdfPool:
    """Pool for an analytic shape with its exact SDF."""
    gen = torch.Generator().manual_seed(seed)
    on, near, uniform = mix_counts(size)
    surface = sample_shape_surface(shape, on + near + holdout, gen, dim=dim)
    noise = torch.randn(near + holdout, dim, generator=gen, dtype=torch.float64) * NEAR_SURFACE_STD
    near_pts = surface[on:on + near] + noise[:near]
    held = surface[on + near:] + noise[near:]
    uni_pts = torch.rand(uniform, dim, generator=gen, dtype=torch.float64) * 2 - 1
    points = torch.cat([surface[:on], near_pts, uni_pts])
    values = torch.cat([torch.zeros(on, dtype=torch.float64), shape.sdf(near_pts), shape.sdf(uni_pts)])
    return SdfPool(points.float(), values.float(), held.float(), shape.sdf(held).float())
