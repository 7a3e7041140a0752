"""The data a field was fitted to, as ``--reference`` gives it: a point cloud or a mesh, or the
training mesh a checkpoint records (``--reference source``).

A point cloud (PLY vertices, XYZ / CSV / TXT with 3 or 6 columns, NPY ``(N, 3)`` or
``(N, 6)``, HDF5 ``points`` with an optional ``normals``) gives points and, where the file has
them, normals; a mesh (a file with triangles: OBJ, OFF, STL, PLY with faces) gives
area-uniform surface samples with its face normals and cotangent mean curvature. Everything
is returned in the field's normalised frame (curvature in its units), where sigma is chosen.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfError, HnfFileNotFoundError, HnfUsageError

__all__ = ["REFERENCE_SAMPLES", "Reference", "read_reference"]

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
    sha = file_sha256(path)
    faces = _faces(path)
    if faces is not None:
        return _mesh_reference(path, center, scale, seed, {"kind": "mesh", "path": str(path), "sha256": sha})
    points, normals = _cloud(path)
    description = {"kind": "point cloud", "path": str(path), "sha256": sha, "count": int(len(points)),
                   "normals": "file" if normals is not None else None}
    return Reference((points - center) * scale, normals, None, description)


def _source_reference(ckpt: Any, center: np.ndarray, scale: float, seed: int) -> Reference | None:
    from hnf_cli.fields.checkpoint import file_sha256

    source = ckpt.source or {}
    if source.get("kind") == "analytic":
        import torch

        from hnf_cli.geometry.shapes import make_shape, sample_shape_surface

        shape = make_shape(source["shape"], **source.get("params", {}))
        pts = sample_shape_surface(shape, 20000, torch.Generator().manual_seed(seed + 12345)).double()
        description = {"kind": "analytic shape", "shape": source["shape"], "count": int(len(pts)),
                       "normals": "exact"}
        # an analytic field is fitted in its normalised frame: the shape's samples are already there
        return Reference(pts.numpy(), shape.normals(pts).numpy(), shape.mean_curvature(pts).numpy(), description)
    path = source.get("path")
    if source.get("kind") != "mesh" or not path or not Path(path).is_file():
        return None
    if source.get("sha256") and file_sha256(path) != source["sha256"]:
        return None
    return _mesh_reference(Path(path), center, scale, seed,
                           {"kind": "training mesh", "path": str(path), "sha256": source.get("sha256")})


def _faces(path: Path) -> np.ndarray | None:
    """The triangles of a mesh file, or None for a point-cloud file."""
    if path.suffix.lower() not in (".obj", ".off", ".stl", ".ply", ".glb"):
        return None
    import trimesh

    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many kinds on bad files
        reason = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise HnfError(f"cannot read --reference {path} ({reason})") from None
    faces = getattr(loaded, "faces", None)
    return np.asarray(faces) if faces is not None and len(faces) else None


def _mesh_reference(path: Path, center: np.ndarray, scale: float, seed: int, description: dict) -> Reference:
    from hnf_cli.evaluation.ground_truth import load_mesh_arrays, mesh_ground_truth

    vertices, faces = load_mesh_arrays(path)
    samples = mesh_ground_truth(vertices, faces, n_samples=REFERENCE_SAMPLES, seed=seed + 54321)
    description = {**description, "count": REFERENCE_SAMPLES, "normals": "mesh faces",
                   "curvature": "cotangent mean curvature"}
    return Reference((samples["points"] - center) * scale, samples["normals"], samples["mean_curvature"] / scale,
                     description)


def _cloud(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(points, normals or None) of a point-cloud file."""
    from hnf_cli.io.points import read_points

    suffix = path.suffix.lower()
    if suffix == ".ply":
        import trimesh

        loaded = trimesh.load(str(path), process=False)
        points = np.asarray(loaded.vertices, dtype=np.float64)
        raw = (getattr(loaded, "metadata", {}) or {}).get("_ply_raw", {}).get("vertex", {}).get("data")
        names = getattr(getattr(raw, "dtype", None), "names", None) or ()
        normals = (np.stack([np.asarray(raw[n], dtype=np.float64).reshape(-1) for n in ("nx", "ny", "nz")], 1)
                   if all(n in names for n in ("nx", "ny", "nz")) else None)
        return points, _checked_normals(normals, len(points), path)
    if suffix == ".npy":
        from hnf_cli.io.points import _read_npy

        array = np.asarray(_read_npy(path), dtype=np.float64)
        if array.ndim == 2 and array.shape[1] == 6:
            return array[:, :3], _checked_normals(array[:, 3:], len(array), path)
        return read_points(path), None
    if suffix in (".h5", ".hdf5"):
        import h5py

        points = read_points(path)
        with h5py.File(path) as f:
            normals = None
            if "normals" in f:
                if f["normals"].shape != (len(points), 3):  # checked before reading: a huge dataset stays on disk
                    raise HnfError(f"--reference {path}: its normals are not {len(points)} finite 3-vectors")
                normals = np.asarray(f["normals"][:], dtype=np.float64)
        return points, _checked_normals(normals, len(points), path)
    if suffix in (".xyz", ".csv", ".txt"):
        from hnf_cli.io.points import parse_points_text

        text = path.read_text(encoding="utf-8", errors="replace")
        first = next((line for line in text.splitlines() if line.strip() and not line.startswith("#")), "")
        if len(first.replace(",", " ").split()) == 6:
            table = parse_points_text(text, dim=6, source=str(path))
            return table[:, :3], _checked_normals(table[:, 3:], len(table), path)
        return read_points(path), None
    return read_points(path), None


def _checked_normals(normals: np.ndarray | None, count: int, path: Path) -> np.ndarray | None:
    if normals is None:
        return None
    if normals.shape != (count, 3) or not np.isfinite(normals).all():
        raise HnfError(f"--reference {path}: its normals are not {count} finite 3-vectors")
    length = np.linalg.norm(normals, axis=1)
    if (length < 1e-9).any():
        return None  # zero normals: the file has none really; estimate them instead
    return normals / length[:, None]
