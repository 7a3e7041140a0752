"""Ground-truth normals and mean curvature sampled on a triangle mesh.

Conventions
-----------
- Normals point outward. Vertex normals are libigl's area-weighted normals
  (each face normal weighted by the face's area). If the mesh's signed volume
  is negative (faces wound inward), the normals are flipped so they still
  point outward.
- Mean curvature is signed and is the *average* of the principal curvatures,
  measured against the outward normal: a sphere of radius ``r`` has
  ``H = +1/r``. Per vertex it is the discrete mean-curvature normal of Meyer
  et al. from the cotangent Laplacian ``L`` (libigl's, negative
  semi-definite) and the Voronoi mass matrix ``M``:
  ``Hn = -M^{-1} L V`` (which equals ``2 H n``) and ``H = <Hn, n> / 2``.
  The sign was checked on an icosphere (``H = +1/r``) and a torus (positive on
  the outer rim, negative on the inner rim).
- Samples are drawn uniformly by area: a face with probability proportional to
  its area, then barycentric coordinates ``(1 - s, s (1 - t), s t)`` with
  ``s = sqrt(u)``, ``u, t ~ U(0, 1)``, from ``numpy.random.default_rng(seed)``.
  Vertex normals (renormalised) and curvatures are interpolated with the same
  barycentric weights.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.geometry.mesh import check_count, check_mesh_arrays, load_trimesh, sample_surface

__all__ = [
    "GROUND_TRUTH_VERSION",
    "cached_mesh_ground_truth",
    "default_cache_dir",
    "interpolate_vertex_values",
    "load_mesh_arrays",
    "mesh_ground_truth",
    "sample_surface",
    "vertex_mean_curvature",
    "vertex_normals",
]

#: Bump when the computation changes, so cached files are recomputed.
GROUND_TRUTH_VERSION = 1

_KEYS = ("points", "normals", "mean_curvature", "face_index", "barycentric")


# --------------------------------------------------------------------------- per vertex


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, oriented outward.

    Parameters
    ----------
    vertices : np.ndarray, shape (V, 3), float
        Vertex positions.
    faces : np.ndarray, shape (F, 3), int
        Triangles, indices into ``vertices``.

    Returns
    -------
    np.ndarray, shape (V, 3), float64
        Unit normals (flipped when the mesh's signed volume is negative).
        Vertices used by no face of positive area get NaN.
    """
    import igl

    V, F = check_mesh_arrays(vertices, faces)
    normals = np.asarray(
        igl.per_vertex_normals(V, F, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA),
        dtype=np.float64,
    )
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = np.where(length > 0, normals / length, np.nan)
    if _signed_volume(V, F) < 0:
        normals = -normals
    return normals


def vertex_mean_curvature(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """Signed discrete mean curvature per vertex (Meyer et al., cotangent Laplacian).

    Parameters
    ----------
    vertices : np.ndarray, shape (V, 3), float
        Vertex positions (length unit ``u``).
    faces : np.ndarray, shape (F, 3), int
        Triangles.
    normals : np.ndarray, shape (V, 3), optional
        Outward unit vertex normals; :func:`vertex_normals` by default.

    Returns
    -------
    np.ndarray, shape (V,), float64, unit 1/u
        ``H = <-M^{-1} L V, n> / 2``: ``+1/r`` on a sphere of radius ``r``.
        Vertices with zero Voronoi area get NaN.
    """
    import igl

    V, F = check_mesh_arrays(vertices, faces)
    if normals is None:
        normals = vertex_normals(V, F)
    L = igl.cotmatrix(V, F)
    M = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_VORONOI)
    mass = np.asarray(M.diagonal(), dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        hn = -np.asarray(L @ V) / mass[:, None]
    hn[~(mass > 0)] = np.nan
    return 0.5 * np.einsum("ij,ij->i", hn, np.asarray(normals, dtype=np.float64))


# --------------------------------------------------------------------------- sampling


def interpolate_vertex_values(
    values: np.ndarray, faces: np.ndarray, face_index: np.ndarray, barycentric: np.ndarray
) -> np.ndarray:
    """Interpolate per-vertex values at surface samples with barycentric weights.

    Parameters
    ----------
    values : np.ndarray, shape (V,) or (V, k)
        Per-vertex values.
    faces : np.ndarray, shape (F, 3), int
        Triangles.
    face_index : np.ndarray, shape (n,), int
        Face of each sample.
    barycentric : np.ndarray, shape (n, 3)
        Barycentric weights of each sample.

    Returns
    -------
    np.ndarray, shape (n,) or (n, k)
        Interpolated values.
    """
    values = np.asarray(values, dtype=np.float64)
    corner = values[np.asarray(faces)[np.asarray(face_index)]]  # (n, 3[, k])
    w = np.asarray(barycentric, dtype=np.float64)
    if values.ndim == 1:
        return np.einsum("nc,nc->n", w, corner)
    return np.einsum("nc,nck->nk", w, corner)


def mesh_ground_truth(
    vertices: np.ndarray, faces: np.ndarray, *, n_samples: int = 2**18, seed: int = 0
) -> dict[str, np.ndarray]:
    """Sample ground-truth normals and mean curvature on a mesh's surface.

    Parameters
    ----------
    vertices : np.ndarray, shape (V, 3)
        Vertex positions (length unit ``u``), e.g. in the mesh's own frame.
    faces : np.ndarray, shape (F, 3), int
        Triangles; the mesh should be closed and consistently oriented.
    n_samples : int, default 2**18
        Number of surface samples ``n``.
    seed : int, default 0
        Seed of the sampler.

    Returns
    -------
    dict
        ``points`` (n, 3) float64 on the surface; ``normals`` (n, 3) outward
        unit normals; ``mean_curvature`` (n,) signed, unit 1/u, ``+1/r`` on a
        sphere; ``face_index`` (n,) int64; ``barycentric`` (n, 3).

    Raises
    ------
    HnfError
        Bad arrays, a mesh without area, or a mesh whose normals or curvature
        are not finite at the sampled faces (degenerate triangles).
    """
    V, F = check_mesh_arrays(vertices, faces)
    normals_v = vertex_normals(V, F)
    curvature_v = vertex_mean_curvature(V, F, normals_v)
    points, face_index, bary = sample_surface(V, F, n_samples, seed=seed)
    normals = interpolate_vertex_values(normals_v, F, face_index, bary)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = normals / length
    curvature = interpolate_vertex_values(curvature_v, F, face_index, bary)
    bad = ~(np.isfinite(normals).all(axis=1) & np.isfinite(curvature) & (length[:, 0] > 1e-12))
    if bad.any():
        raise HnfError(
            f"ground truth is undefined at {int(bad.sum())} of {len(bad)} samples "
            "(degenerate triangles or opposite normals meeting); clean the mesh, e.g. "
            "remove degenerate faces and fix its orientation"
        )
    return {
        "points": points,
        "normals": normals,
        "mean_curvature": curvature,
        "face_index": face_index,
        "barycentric": bary,
    }


# --------------------------------------------------------------------------- cache


def default_cache_dir() -> Path:
    """Folder of cached ground truth.

    ``$HNF_CACHE_DIR/ground_truth`` when ``HNF_CACHE_DIR`` is set (the root of
    all hnf caches), else ``$XDG_CACHE_HOME/hnf/ground_truth``, else
    ``~/.cache/hnf/ground_truth``.
    """
    from hnf_cli.io.cache import cache_root

    return cache_root() / "ground_truth"


def load_mesh_arrays(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Load a triangle mesh as arrays, merging vertices at identical positions.

    Files often split vertices along texture or normal seams; merging them
    (exact duplicates only) keeps normals and curvature continuous there.
    Faces that become degenerate (a repeated vertex) are dropped.

    Parameters
    ----------
    path : str or Path
        Any mesh format trimesh reads (OBJ, PLY, OFF, STL, ...).

    Returns
    -------
    vertices : np.ndarray, shape (V, 3), float64
    faces : np.ndarray, shape (F, 3), int64
    """
    from hnf_cli.io.limits import check_regular_file
    from hnf_cli.io.ply_header import check_ply_file

    path = Path(path)
    if not path.exists():
        raise HnfUsageError(f"mesh file {path} does not exist; check the path")
    check_regular_file(path, "mesh file")  # a folder, device or FIFO is refused unopened
    if path.suffix.lower() == ".ply":
        check_ply_file(path, "mesh file")  # its declared counts against its size, before trimesh allocates
    try:
        mesh = load_trimesh(path, "mesh file", process=False, force="mesh")  # opens no mtllib/texture/buffer file
    except HnfError:
        raise
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise HnfError(f"cannot read mesh {path}: {first}") from exc
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if faces.ndim != 2 or faces.shape[0] == 0:
        raise HnfError(f"mesh {path} has no triangles; pass a triangle mesh")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(vertices):
        raise HnfError(f"mesh {path}: its faces index vertices {faces.min()}..{faces.max()} but it has {len(vertices)} "
                       "vertices; the file is corrupt or crafted")
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return unique, np.ascontiguousarray(faces[keep])


def cached_mesh_ground_truth(
    mesh_path: str | Path,
    *,
    n_samples: int = 2**18,
    seed: int = 0,
    cache_dir: str | Path | None = None,
) -> dict[str, np.ndarray]:
    """:func:`mesh_ground_truth` of a mesh file, cached on disk as HDF5.

    The cache key is the sha256 of the mesh file's bytes with ``n_samples``,
    ``seed`` and :data:`GROUND_TRUTH_VERSION`, so editing the mesh or changing
    a setting recomputes. Points are in the mesh file's own frame. A
    corrupted cache file is recomputed; a cache folder that cannot be written
    only gives a warning.

    Parameters
    ----------
    mesh_path : str or Path
        Mesh file (loaded with :func:`load_mesh_arrays`).
    n_samples : int, default 2**18
        Number of surface samples.
    seed : int, default 0
        Seed of the sampler.
    cache_dir : str or Path, optional
        Cache folder; :func:`default_cache_dir` by default.

    Returns
    -------
    dict
        As :func:`mesh_ground_truth`.
    """
    mesh_path = Path(mesh_path)
    if not mesh_path.is_file():
        raise HnfUsageError(f"mesh file {mesh_path} does not exist; check the path")
    n = check_count(n_samples)
    seed = int(seed)
    digest = _sha256(mesh_path)
    folder = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    cache_file = folder / f"{digest[:24]}-n{n}-s{seed}-v{GROUND_TRUTH_VERSION}.h5"
    settings: dict[str, Any] = {
        "mesh_sha256": digest,
        "n_samples": n,
        "seed": seed,
        "version": GROUND_TRUTH_VERSION,
    }
    cached = _read_cache(cache_file, settings)
    if cached is not None:
        return cached
    vertices, faces = load_mesh_arrays(mesh_path)
    result = mesh_ground_truth(vertices, faces, n_samples=n, seed=seed)
    try:
        from hnf_cli.io.outputs import write_hdf5

        folder.mkdir(parents=True, exist_ok=True)
        write_hdf5(
            cache_file,
            {k: result[k] for k in _KEYS},
            {**settings, "mesh_path": str(mesh_path.resolve())},
            force=True,
        )
    except (OSError, HnfError) as exc:
        warnings.warn(f"could not cache ground truth in {folder}: {exc}", stacklevel=2)
    return result


def _read_cache(cache_file: Path, settings: dict[str, Any]) -> dict[str, np.ndarray] | None:
    if not cache_file.is_file():
        return None
    try:
        import h5py

        with h5py.File(cache_file, "r") as f:
            for key, value in settings.items():
                stored = f.attrs.get(key)
                stored = stored.decode() if isinstance(stored, bytes) else stored
                if stored is None or stored != value:
                    return None
            # shapes first: a crafted cache must not make us read (or inflate) more than n rows
            if any(not isinstance(f.get(k), h5py.Dataset) or f[k].ndim < 1 or f[k].shape[0] != settings["n_samples"]
                   or math.prod(f[k].shape[1:]) > 3 for k in _KEYS):
                return None
            out = {k: np.asarray(f[k][()]) for k in _KEYS}
    except Exception:  # a truncated or foreign file: recompute
        return None
    if len(out["points"]) != settings["n_samples"]:
        return None
    return out


# --------------------------------------------------------------------------- helpers


def _signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    centre = V.mean(axis=0)
    a, b, c = V[F[:, 0]] - centre, V[F[:, 1]] - centre, V[F[:, 2]] - centre
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def ground_truth_at_points(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> dict[str, np.ndarray]:
    """Ground truth at arbitrary points: the normal and mean curvature interpolated at
    each point's closest point on the mesh (same conventions as :func:`mesh_ground_truth`).

    Returns ``normals`` (n, 3), ``mean_curvature`` (n,) and ``distance`` (n,) to the mesh.
    """
    import point_cloud_utils as pcu

    V, F = check_mesh_arrays(vertices, faces)
    normals = vertex_normals(V, F)
    curvature = vertex_mean_curvature(V, F, normals)
    dist, face_index, bary = pcu.closest_points_on_mesh(np.ascontiguousarray(points, dtype=np.float64), V,
                                                        np.ascontiguousarray(F, dtype=np.int32))
    face_index = np.asarray(face_index, dtype=np.int64)
    n = interpolate_vertex_values(normals, F, face_index, bary)
    n /= np.linalg.norm(n, axis=1, keepdims=True).clip(1e-300)
    return {"normals": n, "mean_curvature": interpolate_vertex_values(curvature, F, face_index, bary),
            "distance": np.asarray(dist, dtype=np.float64)}
