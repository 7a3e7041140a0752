"""Triangle meshes with per-vertex normals, scalars and colours, written atomically.

The format follows the extension:

- ``.ply``: binary little-endian; vertex properties ``x y z nx ny nz``, then ``red green
  blue`` (uchar) with colours, then one ``float`` per scalar (a scalar named ``quality``
  is what MeshLab maps to its per-vertex quality / colour ramp); faces as ``list uchar
  int vertex_indices``.
- ``.obj``: ``v`` and ``vn`` lines and faces ``f a//a b//b c//c`` (1-based); OBJ has no
  per-vertex scalars, so scalars are left out (say ``.ply`` to keep them).
- ``.off``: ``OFF`` or, with colours, ``COFF`` (RGBA per vertex); no normals or scalars.
- ``.glb``: binary glTF through trimesh, with normals and vertex colours.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from hnf_cli.errors import HnfUsageError
from hnf_cli.io.atomic import atomic_output

MESH_FORMATS = (".ply", ".obj", ".off", ".glb")


def check_mesh_output(path: str | Path) -> str:
    """The lower-case extension of a mesh output, refused unless it is one of :data:`MESH_FORMATS`."""
    suffix = Path(path).suffix.lower()
    if suffix not in MESH_FORMATS:
        raise HnfUsageError(f"mesh output {path} must end in one of {', '.join(MESH_FORMATS)}")
    return suffix


def write_mesh(path: str | Path, vertices: np.ndarray, faces: np.ndarray, *, normals: np.ndarray | None = None,
               scalars: Mapping[str, np.ndarray] | None = None, colors: np.ndarray | None = None,
               force: bool = False) -> Path:
    """Write a triangle mesh (see the module doc for what each format keeps).

    Parameters
    ----------
    vertices : (V, 3) float positions; faces : (F, 3) int vertex indices.
    normals : (V, 3) unit normals; scalars : name -> (V,) values; colors : (V, 3) uint8.
    force : overwrite an existing file.

    Examples
    --------
    >>> import tempfile, trimesh
    >>> box = trimesh.creation.box()
    >>> path = Path(tempfile.mkdtemp()) / "box.ply"
    >>> _ = write_mesh(path, box.vertices, box.faces, scalars={"quality": box.vertices[:, 0]})
    >>> len(trimesh.load(path, process=False).faces)
    12
    """
    suffix = check_mesh_output(path)
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    n = len(vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise HnfUsageError(f"a mesh needs (V, 3) vertices and (F, 3) faces, got {vertices.shape} and {faces.shape}")
    for name, array, shape in (("normals", normals, (n, 3)), ("colors", colors, (n, 3))):
        if array is not None and np.shape(array) != shape:
            raise HnfUsageError(f"{name} have shape {np.shape(array)}, expected {shape}")
    scalars = dict(scalars or {})
    for name, values in scalars.items():
        if np.shape(values) != (n,) or not name.isidentifier():
            raise HnfUsageError(f"scalar {name!r} must be a (V,) array with an identifier name")
    if suffix == ".glb":
        data = _glb_bytes(vertices, faces, normals, colors)
    elif suffix == ".ply":
        data = _ply_bytes(vertices, faces, normals, scalars, colors)
    elif suffix == ".obj":
        data = _obj_bytes(vertices, faces, normals)
    else:
        data = _off_bytes(vertices, faces, colors)
    with atomic_output(path, force=force) as tmp:
        Path(tmp).write_bytes(data)
    return Path(path)


def _ply_bytes(vertices, faces, normals, scalars, colors) -> bytes:
    fields: list[tuple[str, str, str, np.ndarray]] = [(a, "<f4", "float", vertices[:, i]) for i, a in enumerate("xyz")]
    if normals is not None:
        fields += [(a, "<f4", "float", np.asarray(normals)[:, i]) for i, a in enumerate(("nx", "ny", "nz"))]
    if colors is not None:
        fields += [(a, "u1", "uchar", np.asarray(colors)[:, i]) for i, a in enumerate(("red", "green", "blue"))]
    fields += [(name, "<f4", "float", np.asarray(values)) for name, values in scalars.items()]
    header = ["ply", "format binary_little_endian 1.0", "comment written by hnf mesh",
              f"element vertex {len(vertices)}"]
    header += [f"property {ply_type} {name}" for name, _, ply_type, _ in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    table = np.empty(len(vertices), dtype=[(name, dtype) for name, dtype, _, _ in fields])
    for name, _, _, values in fields:
        table[name] = values
    face_table = np.empty(len(faces), dtype=[("count", "u1"), ("index", "<i4", (3,))])
    face_table["count"] = 3
    face_table["index"] = faces
    return ("\n".join(header) + "\n").encode("ascii") + table.tobytes() + face_table.tobytes()


def _obj_bytes(vertices, faces, normals) -> bytes:
    lines = ["# written by hnf mesh"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
    if normals is not None:
        lines += [f"vn {x:.7g} {y:.7g} {z:.7g}" for x, y, z in np.asarray(normals)]
        lines += [f"f {a}//{a} {b}//{b} {c}//{c}" for a, b, c in faces + 1]
    else:
        lines += [f"f {a} {b} {c}" for a, b, c in faces + 1]
    return ("\n".join(lines) + "\n").encode("ascii")


def _off_bytes(vertices, faces, colors) -> bytes:
    lines = ["COFF" if colors is not None else "OFF", f"{len(vertices)} {len(faces)} 0"]
    if colors is not None:
        lines += [f"{x:.9g} {y:.9g} {z:.9g} {r} {g} {b} 255" for (x, y, z), (r, g, b) in zip(vertices, colors)]
    else:
        lines += [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
    lines += [f"3 {a} {b} {c}" for a, b, c in faces]
    return ("\n".join(lines) + "\n").encode("ascii")


def _glb_bytes(vertices, faces, normals, colors) -> bytes:
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, vertex_normals=normals, process=False)
    if colors is not None:
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.column_stack(
            [colors, np.full(len(colors), 255, np.uint8)]))
    return mesh.export(file_type="glb", include_normals=normals is not None)
