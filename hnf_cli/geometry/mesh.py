"""Load a triangle mesh, check that it has a valid signed distance, normalise it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hnf_cli.errors import HnfError, HnfFileNotFoundError, HnfUsageError

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
HALF_EXTENT = 0.9  # the longest half-extent after normalisation (DESIGN.md section 3)


@dataclass(frozen=True)
class Mesh:
    """A watertight triangle mesh: vertices (V, 3) float64, faces (F, 3) int64."""

    vertices: np.ndarray
    faces: np.ndarray
    path: str | None = None


class _NoSideFiles:
    """A trimesh resolver that opens nothing: an OBJ's ``mtllib``, a PLY's texture and a glTF's
    buffer or image ``uri`` name files (a FIFO, ``/dev/zero``, anything readable) that hnf never
    reads; asking for one is an OSError (trimesh then skips materials, or fails on a buffer)."""

    def get(self, name: str) -> bytes:
        raise OSError(f"hnf does not read files a mesh refers to ({str(name)[:60]!r})")

    __getitem__ = get

    def keys(self) -> list[str]:
        return []

    def __contains__(self, name: object) -> bool:
        return False

    def namespaced(self, namespace: str) -> _NoSideFiles:
        return self

    def write(self, name: str, data: object) -> None:
        raise OSError("hnf writes no files through a mesh resolver")


def load_trimesh(path: str | Path, what: str = "mesh", **options: object) -> object:
    """``trimesh.load`` of the regular file ``path`` (checked by the caller) that opens no other file.

    The file is opened here and handed over with its suffix as type, no materials and a resolver
    that refuses every side file (:class:`_NoSideFiles`), so a crafted ``mtllib`` or buffer ``uri``
    naming a FIFO or device cannot block or feed it. ``options`` go to ``trimesh.load``
    (``process``, ``force``). A PLY's list rows are then checked against their declared counts
    (:func:`~hnf_cli.io.ply_header.check_ply_lists`; ``what`` names the file's role in its message).
    """
    import trimesh

    from hnf_cli.io.ply_header import check_ply_lists

    path = Path(path)
    with open(path, "rb") as handle:
        loaded = trimesh.load(handle, file_type=path.suffix.lower().lstrip(".") or None, resolver=_NoSideFiles(),
                              skip_materials=True, **options)
    if path.suffix.lower() == ".ply":
        check_ply_lists(path, loaded, what)
    return loaded


def load_mesh(path: str | Path) -> Mesh:
    """Read a watertight triangle mesh; raise HnfError with a clear reason otherwise."""
    path = Path(path)
    if not path.exists():
        raise HnfFileNotFoundError(f"mesh {path} does not exist; check the path")
    if path.is_dir():
        raise HnfError(f"mesh {path} is a folder, not a file; pass the mesh file inside it")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise HnfUsageError(f"mesh {path} has unsupported format {path.suffix or '(none)'!r}; "
                            f"use one of {', '.join(MESH_SUFFIXES)}")
    from hnf_cli.io.limits import check_regular_file
    from hnf_cli.io.ply_header import check_ply_file

    if check_regular_file(path, "mesh") == 0:  # a device or FIFO is refused unopened
        raise HnfError(f"mesh {path} is empty (0 bytes); pass a closed triangle mesh")
    if path.suffix.lower() == ".ply":
        check_ply_file(path, "mesh")  # its declared counts against its size, before trimesh allocates
    try:
        loaded = load_trimesh(path, "mesh", force="mesh", process=True)
    except HnfError:
        raise
    except Exception as exc:
        reason = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise HnfError(f"cannot read mesh {path}: {reason}; is it really a {path.suffix} mesh file?") from None
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    if len(faces) == 0 or len(vertices) < 4:
        raise HnfError(f"mesh {path} has no triangles; a closed triangle mesh is needed")
    if not np.isfinite(vertices).all():
        raise HnfError(f"mesh {path} has NaN or infinite vertex coordinates; fix or re-export the mesh")
    area = float(loaded.area)
    extent = float(np.ptp(vertices, axis=0).max())
    if not area > 1e-12 * max(extent, 1e-300) ** 2 or extent == 0:
        raise HnfError(f"mesh {path} is degenerate (zero area or zero extent); pass a closed mesh that "
                       "encloses a volume")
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


def check_mesh_arrays(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and faces (F, 3) int64, checked for shape, range and finiteness."""
    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F_in = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] == 0:
        raise HnfError(f"mesh vertices have shape {V.shape}, expected (V, 3) with V > 0")
    if F_in.ndim != 2 or F_in.shape[1] != 3 or F_in.shape[0] == 0:
        raise HnfError(f"mesh faces have shape {F_in.shape}, expected (F, 3) triangles with F > 0")
    if not np.issubdtype(F_in.dtype, np.integer):
        raise HnfError(f"mesh faces must be integer indices, got dtype {F_in.dtype}")
    F = np.ascontiguousarray(F_in, dtype=np.int64)
    if F.min() < 0 or F.max() >= V.shape[0]:
        raise HnfError(
            f"mesh faces index vertices {F.min()}..{F.max()} but there are {V.shape[0]}; the mesh is corrupt"
        )
    if not np.isfinite(V).all():
        raise HnfError("mesh vertices hold NaN or infinite coordinates; fix the mesh")
    return V, F


def check_count(n_samples: int) -> int:
    """A positive integer sample count, or HnfUsageError."""
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise HnfUsageError(f"n_samples must be a positive integer, got {n_samples!r}")
    return int(n_samples)


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area (F,) of each triangle."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n_samples: int, *, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample points uniformly by area on a triangle mesh.

    Parameters
    ----------
    vertices : np.ndarray, shape (V, 3)
        Vertex positions.
    faces : np.ndarray, shape (F, 3), int
        Triangles.
    n_samples : int
        Number of points ``n``.
    seed : int, default 0
        Seed of ``numpy.random.default_rng``; the same seed gives the same points.

    Returns
    -------
    points : np.ndarray, shape (n, 3), float64
    face_index : np.ndarray, shape (n,), int64
        Face that holds each point.
    barycentric : np.ndarray, shape (n, 3), float64
        Weights of the face's three vertices (non-negative, summing to 1).
    """
    V, F = check_mesh_arrays(vertices, faces)
    n = check_count(n_samples)
    areas = face_areas(V, F)
    cdf = np.cumsum(areas)
    total = cdf[-1]
    if not (np.isfinite(total) and total > 0):
        raise HnfError("mesh has zero surface area; check that its faces are not degenerate")
    rng = np.random.default_rng(seed)
    face_index = np.searchsorted(cdf, rng.random(n) * total, side="right")
    face_index = np.minimum(face_index, len(F) - 1).astype(np.int64)
    # a zero-area face can only be drawn by a tie at its cdf step; move it forward
    face_index = _skip_empty_faces(face_index, areas)
    u, t = rng.random(n), rng.random(n)
    s = np.sqrt(u)
    bary = np.stack([1.0 - s, s * (1.0 - t), s * t], axis=1)
    corners = V[F[face_index]]  # (n, 3 corners, 3)
    points = np.einsum("nk,nkd->nd", bary, corners)
    return points, face_index, bary


def _skip_empty_faces(face_index: np.ndarray, areas: np.ndarray) -> np.ndarray:
    empty = areas[face_index] <= 0
    if not empty.any():
        return face_index
    positive = np.flatnonzero(areas > 0)
    pos = np.searchsorted(positive, face_index[empty])
    face_index = face_index.copy()
    face_index[empty] = positive[np.minimum(pos, len(positive) - 1)]
    return face_index
