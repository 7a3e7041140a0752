"""Read query points from files or standard input.

Every reader returns a C-contiguous ``(N, dim)`` float64 array, checked for
shape, emptiness and non-finite values, so commands can trust it.

Supported inputs (chosen by the file extension, case-insensitive):

- ``.ply``, ``.obj``, ``.off``, ``.stl``: the vertices of a mesh or point cloud
  (read with trimesh, in file order; STL has no shared vertices, so its
  duplicated corners are merged).
- ``.npy``: a 2D array of shape ``(N, dim)``.
- ``.h5``, ``.hdf5``: the dataset ``points``, or else the only 2D dataset.
- ``.zarr``: a Zarr directory store (an array, or a group with array ``points``).
- ``.csv``, ``.xyz``, ``.txt``: a text table separated by whitespace and/or
  commas, optional header line, ``#`` comment lines; the first ``dim``
  columns are used.
- ``-``: the same text table read from standard input.

Errors: an unknown extension or a bad ``dim`` raise
:class:`~hnf_cli.errors.HnfUsageError` (exit code 2); a missing file or one
whose content cannot be used (unreadable, empty, wrong shape, NaN or infinite
values) raises :class:`~hnf_cli.errors.HnfError` (exit code 1, like a missing
checkpoint or mesh).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import TextIO

import numpy as np

from hnf_cli.errors import HnfError, HnfFileNotFoundError, HnfUsageError
from hnf_cli.io.limits import check_allocation, check_regular_file, memory_budget_bytes

__all__ = [
    "MESH_EXTENSIONS",
    "SUPPORTED_EXTENSIONS",
    "TEXT_EXTENSIONS",
    "NUMERIC_KINDS",
    "check_in_domain",
    "check_numeric_dtype",
    "hdf5_dataset",
    "npy_header",
    "parse_points_text",
    "read_points",
]

MESH_EXTENSIONS: tuple[str, ...] = (".ply", ".obj", ".off", ".stl")
NPY_EXTENSIONS: tuple[str, ...] = (".npy",)
HDF5_EXTENSIONS: tuple[str, ...] = (".h5", ".hdf5")
TEXT_EXTENSIONS: tuple[str, ...] = (".csv", ".xyz", ".txt")
SUPPORTED_EXTENSIONS: tuple[str, ...] = MESH_EXTENSIONS + NPY_EXTENSIONS + HDF5_EXTENSIONS + TEXT_EXTENSIONS


def read_points(path: str | Path, *, dim: int = 3) -> np.ndarray:
    """Read query points from a file, or from standard input when ``path`` is ``"-"``.

    Parameters
    ----------
    path : str or Path
        Input file (format chosen by extension, see the module docstring) or
        ``"-"`` for a text table on standard input.
    dim : int, default 3
        Number of coordinates per point, ``m`` of the field's domain.

    Returns
    -------
    np.ndarray, shape (N, dim), float64
        The points, in the coordinates of the file (no normalisation).

    Raises
    ------
    HnfUsageError
        The file has an unsupported extension, or ``dim`` is not a positive integer.
    HnfError
        The file does not exist, is a folder, cannot be read, holds no points,
        has the wrong shape, or holds NaN or infinite values.
    """
    if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
        raise HnfUsageError(f"dim must be a positive integer, got {dim!r}")
    dim = int(dim)
    if str(path) == "-":
        return _read_stdin(dim)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".zarr":  # a Zarr directory store (read block by block by hnf_cli.io.point_stream)
        from hnf_cli.io.point_stream import read_zarr

        return read_zarr(path, dim=dim)
    if not path.exists():
        raise HnfFileNotFoundError(f"points file {path} does not exist; check the path")
    if path.is_dir():
        raise HnfError(f"points path {path} is a folder; pass a points file")
    check_regular_file(path, "points file")  # a device or FIFO is refused unopened
    if suffix not in SUPPORTED_EXTENSIONS:
        raise HnfUsageError(
            f"cannot read points from {path}: unknown extension {suffix or '(none)'!r}; "
            f"supported: {', '.join(SUPPORTED_EXTENSIONS)} or '-' for stdin"
        )
    if suffix in MESH_EXTENSIONS:
        points = _read_mesh_vertices(path, dim)
    elif suffix in NPY_EXTENSIONS:
        points = _read_npy(path)
    elif suffix in HDF5_EXTENSIONS:
        points = _read_hdf5(path)
    else:
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise HnfError(f"cannot read points file {path}: {_reason(exc)}") from exc
        points = parse_points_text(text, dim=dim, source=str(path))
    return _validate(points, dim, str(path))


def parse_points_text(text: str, *, dim: int = 3, source: str = "<text>") -> np.ndarray:
    """Parse a text table of points.

    Columns are separated by whitespace and/or commas. Blank lines and lines
    starting with ``#`` are skipped; the first remaining line is taken as a
    header when it does not parse as numbers. Only the first ``dim`` columns
    of each row are used; extra columns are ignored.

    Parameters
    ----------
    text : str
        The whole table.
    dim : int, default 3
        Number of coordinates per point.
    source : str
        Name of the input, used in error messages.

    Returns
    -------
    np.ndarray, shape (N, dim), float64
        The points (not yet checked for emptiness or finiteness).

    Raises
    ------
    HnfError
        A row has fewer than ``dim`` columns or a value is not a number.
    """
    rows: list[list[float]] = []
    header_allowed = True
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").replace(";", " ").split()
        try:
            values = [float(f) for f in fields[:dim]]
        except ValueError as exc:
            if header_allowed:
                header_allowed = False
                continue
            bad = next(f for f in fields[:dim] if not _is_float(f))
            raise HnfError(
                f"{source} line {lineno}: cannot read {bad!r} as a number; only the first line may be a header"
            ) from exc
        header_allowed = False
        if len(values) < dim:
            raise HnfError(
                f"{source} line {lineno}: found {len(values)} column(s), expected at least {dim} (one per coordinate)"
            )
        rows.append(values)
    if not rows:
        return np.zeros((0, dim), dtype=np.float64)
    return np.asarray(rows, dtype=np.float64)


def check_in_domain(points_normalised: np.ndarray, bound: float = 1.0) -> None:
    """Check that points lie in the field's domain ``[-bound, bound]^m``.

    Parameters
    ----------
    points_normalised : np.ndarray, shape (N, m)
        Points already mapped to the field's normalised frame.
    bound : float, default 1.0
        Half-width of the domain cube.

    Raises
    ------
    HnfUsageError
        Some points lie outside the cube; the message says how many and
        hints that points must be given in the mesh's frame.
    """
    pts = np.asarray(points_normalised, dtype=np.float64)
    if pts.ndim != 2:
        raise HnfUsageError(f"points must have shape (N, m), got {pts.shape}")
    outside = ~np.all(np.abs(pts) <= bound, axis=1)
    n_out = int(outside.sum())
    if n_out:
        m = pts.shape[1]
        worst = float(np.nanmax(np.abs(pts[outside]))) if np.isfinite(pts[outside]).any() else float("nan")
        raise HnfUsageError(
            f"{n_out} of {len(pts)} points lie outside the field's domain "
            f"[-{bound:g}, {bound:g}]^{m} (largest |coordinate| {worst:.4g} after "
            "normalisation); pass points in the mesh's original frame, within its "
            "bounding box"
        )


# --------------------------------------------------------------------------- helpers


def _read_stdin(dim: int, stream: TextIO | None = None) -> np.ndarray:
    stream = sys.stdin if stream is None else stream
    if stream is None:
        raise HnfUsageError("no standard input to read points from; pass a points file")
    isatty = getattr(stream, "isatty", None)
    if callable(isatty) and isatty():
        raise HnfUsageError(
            "reading points from stdin ('-') but stdin is a terminal; pipe a points table in or pass a file"
        )
    try:
        text = stream.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise HnfError(f"cannot read points from stdin: {_reason(exc)}") from exc
    points = parse_points_text(text, dim=dim, source="stdin")
    return _validate(points, dim, "stdin")


def _read_mesh_vertices(path: Path, dim: int) -> np.ndarray:
    if dim != 3:
        raise HnfUsageError(
            f"{path}: mesh formats hold 3D vertices but dim is {dim}; use a .npy, .h5 or text file for other dimensions"
        )
    try:
        import trimesh
    except ImportError as exc:  # pragma: no cover - trimesh is a dependency
        raise HnfError("reading mesh files needs trimesh; pip install trimesh") from exc
    if path.suffix.lower() == ".ply":
        from hnf_cli.io.ply_header import check_ply_file

        check_ply_file(path, "points file")  # its declared counts against its size, before trimesh allocates
    merge = path.suffix.lower() == ".stl"
    try:
        from hnf_cli.geometry.mesh import load_trimesh

        loaded = load_trimesh(path, "points file", process=merge)  # opens no mtllib / texture / buffer file
    except ImportError as exc:  # trimesh guesses the encoding of non-UTF-8 text
        raise HnfError(
            f"cannot read points from {path}: the file is not UTF-8 text (binary or "
            f"another encoding); check that it really is a {path.suffix} file"
        ) from exc
    except HnfError:
        raise
    except Exception as exc:  # trimesh raises many kinds on bad files
        raise HnfError(f"cannot read points from {path}: {_reason(exc)}") from exc
    if isinstance(loaded, trimesh.Scene):
        parts = [np.asarray(g.vertices, dtype=np.float64) for g in loaded.dump() if hasattr(g, "vertices")]
        vertices = np.concatenate(parts) if parts else np.zeros((0, 3))
    elif hasattr(loaded, "vertices"):
        vertices = np.asarray(loaded.vertices, dtype=np.float64)
    else:
        raise HnfError(f"cannot read points from {path}: trimesh found no vertices")
    return vertices.reshape(-1, 3) if vertices.size == 0 else vertices


NUMERIC_KINDS = "fiu"
"""numpy dtype kinds a points, normals or reference array may have (float, signed, unsigned)."""


def check_numeric_dtype(dtype: np.dtype, what: str) -> None:
    """Refuse (one line naming ``what``) a dtype that is not a plain float or integer, from a
    header before any data is read: a ``|V1000000000``, ``S100000000`` or object array is
    neither points nor cheap to read."""
    dtype = np.dtype(dtype)
    if dtype.names is not None or dtype.subdtype is not None or dtype.kind not in NUMERIC_KINDS:
        shown = str(dtype)
        raise HnfError(f"{what}: its dtype is {shown[:40] + '...' if len(shown) > 40 else shown}, not a numeric "
                       "(float or integer) array; store the points as a float32 / float64 float array")


def npy_header(path: Path, what: str) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, fortran order, dtype, data offset in bytes) of a ``.npy`` file, from its header alone,
    checked: a numeric dtype (:func:`check_numeric_dtype`) and data that fits the file
    (prod(shape) * itemsize <= file size - offset); else :class:`HnfError` naming ``what``."""
    try:
        with open(path, "rb") as handle:
            version = np.lib.format.read_magic(handle)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read_header(handle)
            offset = handle.tell()
    except (OSError, ValueError, EOFError, TypeError) as exc:
        raise HnfError(f"cannot read {what}: not a numeric .npy array file ({_reason(exc).split('.')[0][:120]}); "
                       "save the points as a float array of shape (N, 3) with numpy.save") from None
    shape = tuple(int(n) for n in shape)
    check_numeric_dtype(dtype, what)
    need, have = math.prod(shape) * dtype.itemsize, path.stat().st_size - offset
    if need > have:
        raise HnfError(f"{what}: its .npy header declares shape {shape} of {dtype} ({need:,} bytes) but the file "
                       f"holds {max(have, 0):,} after the header (truncated, corrupt or crafted)")
    return shape, bool(fortran), dtype, offset


def hdf5_dataset(f: object, name: str, what: str) -> object | None:
    """The dataset ``name`` of the open h5py file ``f``, or None when there is no such link.

    Only a plain dataset stored in the file is read: the link must be a hard link (an
    ExternalLink or SoftLink may name a FIFO, a device or another file), and a dataset with
    external raw storage or a virtual one (whose data lies in other files) is refused, as is a
    non-numeric dtype (:func:`check_numeric_dtype`) — each one line naming ``what``.
    """
    import h5py

    link = f.get(name, getlink=True)  # the link itself: an external or soft one is not followed
    if link is None:
        return None
    if not isinstance(link, h5py.HardLink):
        raise HnfError(f"{what}: '{name}' is an HDF5 {type(link).__name__} to data elsewhere; hnf reads only "
                       "datasets stored in the file itself")
    dataset = f[name]
    if not isinstance(dataset, h5py.Dataset):
        raise HnfError(f"{what}: '{name}' is a {type(dataset).__name__}, not a dataset")
    if dataset.is_virtual or dataset.external:
        raise HnfError(f"{what}: dataset '{name}' keeps its data in other files "
                       f"({'virtual' if dataset.is_virtual else 'external storage'}); hnf reads only data stored in "
                       "the file itself")
    check_numeric_dtype(dataset.dtype, f"{what} dataset '{name}'")
    return dataset


def _check_declared_size(path: Path, shape: tuple[int, ...], itemsize: int = 8) -> None:
    """Refuse a point file whose declared array (``itemsize`` bytes per value as stored, then
    float64) would not fit the memory budget."""
    check_allocation(f"points file {path} (declared shape {shape})", max(itemsize, 8) * math.prod(shape),
                     memory_budget_bytes(), "use fewer points per file, or raise the budget with HNF_MAX_MEMORY_MB")


def _read_npy(path: Path) -> np.ndarray:
    # the header alone first: its dtype, shape and size are checked before the data is read
    shape, _, dtype, _ = npy_header(path, f"points file {path}")
    _check_declared_size(path, shape, dtype.itemsize)
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise HnfError(
            f"cannot read points from {path}: not a numeric .npy array file ({_reason(exc).split('.')[0]}); "
            "save the points as a float array of shape (N, 3) with numpy.save"
        ) from exc
    return _as_float(arr, str(path))


def _read_hdf5(path: Path) -> np.ndarray:
    try:
        import h5py
    except ImportError as exc:  # pragma: no cover - h5py is a dependency
        raise HnfError("reading .h5 files needs h5py; pip install h5py") from exc
    try:
        with h5py.File(path, "r") as f:
            dataset = hdf5_dataset(f, "points", f"points file {path}")
            if dataset is None:
                found: list[tuple[str, tuple[int, ...]]] = []

                def visit(name: str, obj: object) -> None:  # visititems follows hard links only
                    if isinstance(obj, h5py.Dataset) and obj.ndim == 2:
                        found.append((name, obj.shape))

                f.visititems(visit)
                if len(found) != 1:
                    listing = ", ".join(f"{n} {s}" for n, s in found) or "none"
                    raise HnfError(
                        f"{path}: no dataset named 'points' and {len(found)} 2D "
                        f"datasets ({listing}); store the points as dataset 'points'"
                    )
                dataset = hdf5_dataset(f, found[0][0], f"points file {path}")
            _check_declared_size(path, dataset.shape, dataset.dtype.itemsize)
            arr = dataset[()]
    except HnfError:
        raise
    except Exception as exc:  # h5py raises OSError, KeyError, ...
        raise HnfError(f"cannot read points from {path}: {_reason(exc)}") from exc
    return _as_float(arr, str(path))


def _as_float(arr: np.ndarray, source: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.names is not None or arr.dtype.kind not in NUMERIC_KINDS:
        raise HnfError(f"{source}: points must be numbers, found dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


def _validate(points: np.ndarray, dim: int, source: str) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != dim:
        raise HnfError(
            f"{source}: points have shape {points.shape}, expected (N, {dim}) "
            f"with one row per point and {dim} coordinates"
        )
    if points.shape[0] == 0:
        raise HnfError(f"{source} holds no points (zero rows); pass a non-empty file")
    bad_rows = int((~np.isfinite(points).all(axis=1)).sum())
    if bad_rows:
        raise HnfError(
            f"{source}: {bad_rows} of {points.shape[0]} rows hold NaN or infinite values; remove or fix them"
        )
    return np.ascontiguousarray(points, dtype=np.float64)


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _reason(exc: BaseException) -> str:
    """One-line reason from an exception (first line, or its type name)."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__
