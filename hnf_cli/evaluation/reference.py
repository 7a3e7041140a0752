"""The data a field was fitted to, as ``--reference`` gives it: a point cloud or a mesh, or the
training mesh a checkpoint records (``--reference source``).

A point cloud (PLY vertices with optional ``nx ny nz`` or PCL's ``normal_x normal_y normal_z``,
XYZ / CSV / TXT with 3 or 6 columns, NPY ``(N, 3)`` or ``(N, 6)``, HDF5 dataset ``points`` with an
optional ``normals``) gives points and, where the file has them, normals; a mesh (a file with
triangles: OBJ, OFF, STL, PLY with faces) gives area-uniform surface samples with its face normals
and cotangent mean curvature. Everything is returned in the field's normalised frame (curvature in
its units), where sigma is chosen.

What a reference file is trusted with (each refusal is one line, exit 1): it must be a regular
file (a device, FIFO or socket is refused before it is opened); a PLY header's declared counts
must fit the file's size (:mod:`hnf_cli.io.ply_header`) before trimesh reads it, and its list rows
their declared counts after; no file a mesh names (OBJ ``mtllib``, textures, glTF buffers) is opened;
faces must index the file's vertices; an HDF5 file must hold a ``points`` dataset (and optional
``normals``) stored in the file itself (a hard link, no external or virtual storage), of numbers; an
NPY header's dtype must be numeric and its shape fit the file. A recorded source
(``--reference source``) must be a record of strings, and an analytic one's parameters finite
numbers within :data:`hnf_cli.geometry.shapes.SHAPE_BOUNDS`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfError, HnfFileNotFoundError, HnfUsageError
from hnf_cli.io.limits import check_regular_file
from hnf_cli.io.ply_header import check_ply_file

__all__ = ["REFERENCE_SAMPLES", "Reference", "ply_vertex_normals", "read_reference"]

MESH_SUFFIXES = (".obj", ".off", ".stl", ".ply", ".glb")
"""Reference suffixes read with trimesh: a mesh when the file has faces, else a point cloud."""

REFERENCE_SAMPLES = 20000
"""Surface samples drawn from a mesh reference."""


@dataclass
class Reference:
    """Reference points (and what they carry) in the field's normalised frame."""

    points: np.ndarray
    """(M, 3) float64."""
    normals: np.ndarray | None
    mean_curvature: np.ndarray | None
    description: dict[str, Any] = field(default_factory=dict)
    """``kind`` (point cloud / mesh / analytic shape), ``path``, ``sha256``, ``count``, ``normals``."""


def read_reference(spec: str | Path, ckpt: Any, *, seed: int = 0) -> Reference | None:
    """The reference ``spec`` (a file, or ``"source"``) of checkpoint ``ckpt``, in its frame.

    ``source`` is the mesh the checkpoint was trained on when it is readable and its sha256
    matches the one recorded (an analytic shape: exact samples); else None, and the caller warns.
    """
    from hnf_cli.fields.checkpoint import file_sha256

    center, scale = np.asarray(ckpt.center, dtype=np.float64), float(ckpt.scale)
    if str(spec) == "source":
        return _source_reference(ckpt, center, scale, seed)
    path = Path(spec)
    if not path.exists():
        raise HnfFileNotFoundError(f"--reference {path} does not exist; pass a point cloud or mesh, or `source`")
    if path.is_dir():
        raise HnfUsageError(f"--reference {path} is a folder; pass a point cloud or mesh file, or `source`")
    check_regular_file(path, "--reference")  # before anything opens it: a FIFO would block, /dev/zero never end
    if path.suffix.lower() == ".ply":
        check_ply_file(path, "--reference")  # its declared counts against its size, before trimesh allocates
    sha = file_sha256(path)
    loaded = _load_mesh_file(path)
    faces = _faces(loaded)
    if faces is not None:
        _check_faces(faces, len(np.asarray(loaded.vertices)), path)
        return _mesh_reference(path, center, scale, seed, {"kind": "mesh", "path": str(path), "sha256": sha})
    points, normals = _cloud(path, loaded)
    description = {"kind": "point cloud", "path": str(path), "sha256": sha, "count": int(len(points)),
                   "normals": "file" if normals is not None else None}
    return Reference((points - center) * scale, normals, None, description)


def _source_reference(ckpt: Any, center: np.ndarray, scale: float, seed: int) -> Reference | None:
    """The recorded source of ``ckpt`` (see :func:`read_reference`), its record type-checked first."""
    from hnf_cli.fields.checkpoint import file_sha256

    source = _checked_source(ckpt.source)
    if source.get("kind") == "analytic":
        import torch

        from hnf_cli.geometry.shapes import make_shape, sample_shape_surface

        try:
            shape = make_shape(source["shape"], **source["params"])
        except HnfUsageError as exc:  # the checkpoint's record is at fault, not the command line
            raise HnfError(f"--reference source: the checkpoint's recorded analytic source is invalid ({exc}); "
                           "pass --reference FILE") from None
        pts = sample_shape_surface(shape, 20000, torch.Generator().manual_seed(seed + 12345)).double()
        description = {"kind": "analytic shape", "shape": source["shape"], "count": int(len(pts)),
                       "normals": "exact"}
        # an analytic field is fitted in its normalised frame: the shape's samples are already there
        return Reference(pts.numpy(), shape.normals(pts).numpy(), shape.mean_curvature(pts).numpy(), description)
    path = source.get("path")
    if source.get("kind") != "mesh" or not path or not Path(path).is_file():
        return None  # is_file: a device or FIFO recorded as the path counts as missing, and is not opened
    if source.get("sha256") and file_sha256(path) != source["sha256"]:
        return None
    return _mesh_reference(Path(path), center, scale, seed,
                           {"kind": "training mesh", "path": str(path), "sha256": source.get("sha256")})


def _checked_source(source: Any) -> dict[str, Any]:
    """A checkpoint's ``source`` record, type-checked: a dict whose ``kind``, ``path``, ``sha256`` and
    ``shape`` are strings where present and whose analytic ``params`` map names to finite numbers;
    else :class:`HnfError` (a corrupt or crafted checkpoint)."""
    import math

    fix = "the checkpoint is corrupt or crafted; pass --reference FILE"
    if source is None:
        return {}
    if not isinstance(source, dict):
        raise HnfError(f"--reference source: the checkpoint's recorded source is {_kind(source)}, not a record "
                       f"of kind, path and sha256; {fix}")
    for key in ("kind", "path", "sha256", "shape"):
        if source.get(key) is not None and not isinstance(source[key], str):
            raise HnfError(f"--reference source: the checkpoint's recorded source {key} is {_kind(source[key])}, "
                           f"not a string; {fix}")
    if source.get("kind") != "analytic":
        return source
    if not source.get("shape"):
        raise HnfError(f"--reference source: the checkpoint's recorded analytic source names no shape; {fix}")
    params = source.get("params", {})
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise HnfError(f"--reference source: the checkpoint's recorded shape params are {_kind(params)}, not a "
                       f"table of numbers; {fix}")
    for name, value in params.items():
        if not isinstance(name, str) or isinstance(value, bool) or not isinstance(value, (int, float)) or not \
                math.isfinite(value):
            raise HnfError(f"--reference source: the checkpoint's recorded shape parameter {str(name)[:40]!r} is "
                           f"{_kind(value)}, not a finite number; {fix}")
    return {**source, "params": params}


def _kind(value: Any) -> str:
    """A short description of a bad value for a message (its type, and a truncated form)."""
    text, name = repr(value), type(value).__name__
    return f"{'an' if name[0] in 'aeiou' else 'a'} {name} ({text[:40] + '...' if len(text) > 40 else text})"


def _load_mesh_file(path: Path) -> Any:
    """trimesh's reading of a mesh-format file (OBJ, OFF, STL, PLY, GLB), or None for other suffixes."""
    if path.suffix.lower() not in MESH_SUFFIXES:
        return None
    from hnf_cli.geometry.mesh import load_trimesh

    try:
        return load_trimesh(path, "--reference", process=False)  # opens no mtllib / texture / buffer file
    except HnfError:
        raise
    except Exception as exc:  # noqa: BLE001 - trimesh raises many kinds on bad files
        reason = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise HnfError(f"cannot read --reference {path} ({reason})") from None


def _faces(loaded: Any) -> np.ndarray | None:
    """The triangles of a loaded mesh file, or None for a point cloud (or a file trimesh does not read)."""
    faces = getattr(loaded, "faces", None)
    return np.asarray(faces) if faces is not None and len(faces) else None


def _check_faces(faces: np.ndarray, count: int, path: Path) -> None:
    """Refuse faces that are not (F, 3) integer indices of the file's ``count`` vertices."""
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise HnfError(f"--reference {path}: its faces are not triangles of vertex indices (shape {faces.shape}, "
                       f"{faces.dtype}); the file is corrupt")
    low, high = int(faces.min()), int(faces.max())
    if low < 0 or high >= count:
        raise HnfError(f"--reference {path}: a face refers to vertex {high if high >= count else low} but the file "
                       f"has {count} vertices (0..{count - 1}); the file is corrupt or crafted")


def _mesh_reference(path: Path, center: np.ndarray, scale: float, seed: int, description: dict) -> Reference:
    from hnf_cli.evaluation.ground_truth import load_mesh_arrays, mesh_ground_truth

    vertices, faces = load_mesh_arrays(path)
    samples = mesh_ground_truth(vertices, faces, n_samples=REFERENCE_SAMPLES, seed=seed + 54321)
    description = {**description, "count": REFERENCE_SAMPLES, "normals": "mesh faces",
                   "curvature": "cotangent mean curvature"}
    return Reference((samples["points"] - center) * scale, samples["normals"], samples["mean_curvature"] / scale,
                     description)


def _cloud(path: Path, loaded: Any) -> tuple[np.ndarray, np.ndarray | None]:
    """(points, normals or None) of a point-cloud file (``loaded``: trimesh's reading of a mesh-format one)."""
    from hnf_cli.io.points import read_points

    suffix = path.suffix.lower()
    if suffix == ".ply":
        points = np.asarray(loaded.vertices, dtype=np.float64).reshape(-1, 3)
        return points, _checked_normals(ply_vertex_normals(loaded, len(points)), len(points), path)
    if suffix == ".npy":
        from hnf_cli.io.points import _read_npy

        array = np.asarray(_read_npy(path), dtype=np.float64)
        if array.ndim == 2 and array.shape[1] == 6:
            return array[:, :3], _checked_normals(array[:, 3:], len(array), path)
        return read_points(path), None
    if suffix in (".h5", ".hdf5"):
        return _hdf5_cloud(path)
    if suffix in (".xyz", ".csv", ".txt"):
        from hnf_cli.io.points import parse_points_text

        text = path.read_text(encoding="utf-8", errors="replace")
        first = next((line for line in text.splitlines() if line.strip() and not line.startswith("#")), "")
        if len(first.replace(",", " ").split()) == 6:
            table = parse_points_text(text, dim=6, source=str(path))
            return table[:, :3], _checked_normals(table[:, 3:], len(table), path)
        return read_points(path), None
    return read_points(path), None


PLY_NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))
"""Vertex property names of normals: ``nx ny nz`` (MeshLab, Open3D, CloudCompare, COLMAP, trimesh)
and ``normal_x normal_y normal_z`` (PCL)."""


def ply_vertex_normals(loaded: Any, count: int) -> np.ndarray | None:
    """(count, 3) float64 vertex normals of a PLY file trimesh read, or None without them.

    trimesh keeps the raw vertex element in ``metadata["_ply_raw"]["vertex"]["data"]``, as a
    structured array (binary files), a dict of ``(N, 1)`` or ``(N,)`` arrays (ASCII files with
    equal rows), or a dict of object arrays of 1-element arrays (ASCII rows of unequal length);
    a mesh it built may also carry them as ``vertex_normals``. All are read here.
    """
    raw = ((getattr(loaded, "metadata", None) or {}).get("_ply_raw") or {}).get("vertex", {}).get("data")
    for names in PLY_NORMAL_NAMES:
        columns = [_ply_column(raw, name, count) for name in names]
        if all(c is not None for c in columns):
            return np.stack(columns, axis=1)
    cache = getattr(loaded, "_cache", None)
    if cache is not None and "vertex_normals" in cache:  # set from the file, not computed from faces
        normals = np.asarray(getattr(loaded, "vertex_normals", None), dtype=np.float64)
        return normals if normals.shape == (count, 3) else None
    return None


def _ply_column(raw: Any, name: str, count: int) -> np.ndarray | None:
    """One scalar vertex property as (count,) float64 from any of trimesh's layouts, or None."""
    names = getattr(getattr(raw, "dtype", None), "names", None)
    if names is not None:
        column = raw[name] if name in names else None
    elif isinstance(raw, dict):
        column = raw.get(name)
    else:
        return None
    if column is None:
        return None
    column = np.asarray(column)
    if column.dtype == object:  # rows of unequal length: one small array per vertex
        parts = [np.asarray(v).reshape(-1) for v in column.reshape(-1)]
        if any(len(p) != 1 for p in parts):
            return None
        column = np.concatenate(parts) if parts else np.zeros(0)
    try:
        column = column.astype(np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return column if len(column) == count else None


def _hdf5_cloud(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(points, normals or None) of an HDF5 reference: dataset ``points``, optional ``normals``."""
    import h5py

    from hnf_cli.io.points import hdf5_dataset, read_points

    what = f"--reference {path}"
    try:
        with h5py.File(path, "r") as f:
            # links and storage checked before anything is read: an external link, soft link, external
            # raw storage or a virtual dataset may name a FIFO or /dev/zero
            has_points = hdf5_dataset(f, "points", what) is not None
            found = sorted(f.keys())[:5]
    except OSError as exc:
        raise HnfError(f"cannot read --reference {path} ({str(exc).splitlines()[0][:120] if str(exc) else 'OSError'})"
                       ) from None
    if not has_points:
        raise HnfError(f"--reference {path} has no dataset 'points' (it holds {', '.join(found) or 'nothing'}); "
                       "store the points as 'points' and their normals as 'normals'")
    points = read_points(path)
    with h5py.File(path, "r") as f:
        normals = None
        dataset = hdf5_dataset(f, "normals", what)
        if dataset is not None:
            # checked before reading: a huge dataset stays on disk
            if dataset.shape != (len(points), 3):
                raise HnfError(f"--reference {path}: its normals are not {len(points)} finite 3-vectors")
            normals = np.asarray(dataset[:], dtype=np.float64)
    return points, _checked_normals(normals, len(points), path)


def _checked_normals(normals: np.ndarray | None, count: int, path: Path) -> np.ndarray | None:
    if normals is None:
        return None
    if normals.shape != (count, 3) or not np.isfinite(normals).all():
        raise HnfError(f"--reference {path}: its normals are not {count} finite 3-vectors")
    length = np.linalg.norm(normals, axis=1)
    if (length < 1e-9).any():
        return None  # zero normals: the file has none really; estimate them instead
    return normals / length[:, None]
