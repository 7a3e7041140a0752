"""Load a triangle mesh, check that it has a valid signed distance, normalise it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hnf_cli.errors import HnfError, HnfUsageError

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
HALF_EXTENT = 0.9  # the longest half-extent after normalisation (DESIGN.md section 3)


@dataclass(frozen=True)
class Mesh:
    """A watertight triangle mesh: vertices (V, 3) float64, faces (F, 3) int64."""

    vertices: np.ndarray
    faces: np.ndarray
    path: str | None = None


def load_mesh(path: str | Path) -> Mesh:
    """Read a watertight triangle mesh; raise HnfError with a clear reason otherwise."""
    import trimesh

    path = Path(path)
    if not path.exists():
        raise HnfError(f"mesh {path} does not exist")
    if path.is_dir():
        raise HnfError(f"mesh {path} is a folder, not a file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise HnfUsageError(f"mesh {path} has unsupported format {path.suffix or '(none)'!r}; "
                            f"use one of {', '.join(MESH_SUFFIXES)}")
    if path.stat().st_size == 0:
        raise HnfError(f"mesh {path} is empty (0 bytes)")
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:
        reason = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise HnfError(f"cannot read mesh {path}: {reason}") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if len(faces) == 0 or len(vertices) < 4:
        raise HnfError(f"mesh {path} has no triangles; a closed triangle mesh is needed")
    if not np.isfinite(vertices).all():
        raise HnfError(f"mesh {path} has non-finite vertex coordinates")
    area = float(loaded.area)
    extent = float(np.ptp(vertices, axis=0).max())
    if not area > 1e-12 * max(extent, 1e-300) ** 2 or extent == 0:
        raise HnfError(f"mesh {path} is degenerate (zero area or zero extent)")
    if not loaded.is_watertight:
        raise HnfError(f"mesh {path} is not watertight, so it has no valid signed distance; "
                       "close its holes first (e.g. with MeshLab or pymeshlab)")
    return Mesh(vertices=vertices, faces=faces, path=str(path))


def normalization_transform(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and scale mapping the bounding box into [-1, 1]^3: x_n = (x - c) * s.

    The bounding-box centre goes to the origin and the longest half-extent to 0.9.
    """
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    center = (lo + hi) / 2
    scale = HALF_EXTENT / float((hi - lo).max() / 2)
    return center, scale


def sample_surface(mesh: Mesh, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform samples on the surface: points (count, 3) and face indices."""
    tri = mesh.vertices[mesh.faces]
    areas = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(areas), size=count, p=areas / areas.sum())
    r1, r2 = np.sqrt(rng.random(count)), rng.random(count)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], axis=1)
    return np.einsum("nk,nkd->nd", bary, tri[face]), face
