"""Atomic writers for the outputs of hnf commands.

Every writer that takes a path writes to a temporary file in the destination
folder and moves it onto the destination only when writing has finished
(:func:`~hnf_cli.io.atomic.atomic_output`), so an interrupted command never leaves a truncated
file, and an existing file survives a failure untouched.

Formats (chosen by :func:`write_output` from the extension):

- ``.h5`` / ``.hdf5``: one dataset per array (gzip level 4), metadata as
  attributes (:func:`write_hdf5`).
- ``.ply``: binary little-endian point cloud with optional normals, colours
  and one float property per scalar (:func:`write_ply_points`).
- ``.npy``: the primary value array (:func:`write_npy`).
- ``.csv``: comma-separated with a plain header line; ``.xyz`` / ``.txt`` and
  ``-`` (standard output): space-separated with a ``#`` header line
  (:func:`write_text_table`).
"""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from hnf_cli.errors import HnfUsageError
from hnf_cli.io.atomic import atomic_output, check_output_path
from hnf_cli.io.encode import colormap, flatten_columns, have_matplotlib, to_jsonable
from hnf_cli.io.encode import hdf5_attr as _hdf5_attr

__all__ = [
    "OUTPUT_EXTENSIONS",
    "atomic_output",
    "check_output_path",
    "colormap",
    "flatten_columns",
    "to_jsonable",
    "write_hdf5",
    "write_json_report",
    "write_npy",
    "write_output",
    "write_ply_points",
    "write_text_table",
]

OUTPUT_EXTENSIONS: tuple[str, ...] = (".h5", ".hdf5", ".ply", ".npy", ".csv", ".xyz", ".txt")

_PLY_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")



# --------------------------------------------------------------------------- writers


def write_hdf5(
    path: str | Path,
    datasets: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any] | None = None,
    *,
    force: bool = False,
    compression_level: int = 4,
) -> Path:
    """Write arrays and metadata to an HDF5 file, atomically.

    Parameters
    ----------
    path : str or Path
        Destination ``.h5`` / ``.hdf5`` file.
    datasets : mapping of str to np.ndarray
        One dataset per entry (a ``/`` in a name makes groups). Arrays with at
        least one element and one dimension are gzip-compressed.
    attrs : mapping of str to value, optional
        File attributes: str, int, float, bool, numpy scalars, ``None``
        (stored as the string ``"none"``), or dict / list / tuple (stored as
        a JSON string, e.g. a nested ``metrics`` attribute).
    force : bool, default False
        Overwrite an existing file.
    compression_level : int, default 4
        gzip level.

    Returns
    -------
    Path
        The written path.
    """
    import h5py

    attrs = dict(attrs or {})
    converted = {key: _hdf5_attr(key, value) for key, value in attrs.items()}
    with atomic_output(path, force=force) as tmp:
        with h5py.File(tmp, "w") as f:
            for name, array in datasets.items():
                arr = np.asarray(array)
                if arr.dtype.kind in "OUS":
                    arr = np.asarray(arr, dtype=object).astype(str).astype(h5py.string_dtype())
                    f.create_dataset(name, data=arr)
                elif arr.ndim >= 1 and arr.size > 0:
                    f.create_dataset(name, data=arr, compression="gzip", compression_opts=compression_level)
                else:
                    f.create_dataset(name, data=arr)
            for key, value in converted.items():
                f.attrs[key] = value
    return Path(path)


def write_ply_points(
    path: str | Path,
    points: np.ndarray,
    normals: np.ndarray | None = None,
    scalars: Mapping[str, np.ndarray] | None = None,
    colors: np.ndarray | None = None,
    *,
    comments: Mapping[str, Any] | None = None,
    force: bool = False,
    double: bool = False,
) -> Path:
    """Write a binary little-endian PLY point cloud, atomically.

    Vertex properties, in order: ``x y z``, then ``nx ny nz`` if ``normals``,
    ``red green blue`` (uchar) if ``colors``, then one ``float`` property per
    scalar. Opens in MeshLab; trimesh reads it as a ``PointCloud`` with the
    scalars in ``metadata["_ply_raw"]["vertex"]["data"]``.

    Parameters
    ----------
    path : str or Path
        Destination ``.ply`` file.
    points : np.ndarray, shape (N, 3)
        Positions.
    normals : np.ndarray, shape (N, 3), optional
        Per-point normals.
    scalars : mapping of str to np.ndarray of shape (N,), optional
        Per-point values; names must be valid PLY identifiers and must not
        clash with the standard properties.
    colors : np.ndarray, shape (N, 3), uint8, optional
        Per-point RGB colours.
    comments : mapping of str to value, optional
        Written as ``comment key=value`` header lines (values JSON-encoded).
    force : bool, default False
        Overwrite an existing file.
    double : bool, default False
        Store coordinates, normals and scalars as ``double`` instead of ``float``.

    Returns
    -------
    Path
        The written path.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise HnfUsageError(f"PLY output needs 3D points of shape (N, 3), got {points.shape}")
    n = points.shape[0]
    ftype, fname = ("<f8", "double") if double else ("<f4", "float")
    fields: list[tuple[str, str, str, np.ndarray]] = []  # name, numpy dtype, ply type, values
    for i, axis in enumerate("xyz"):
        fields.append((axis, ftype, fname, points[:, i]))
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != (n, 3):
            raise HnfUsageError(f"normals have shape {normals.shape}, expected ({n}, 3)")
        for i, axis in enumerate(("nx", "ny", "nz")):
            fields.append((axis, ftype, fname, normals[:, i]))
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (n, 3):
            raise HnfUsageError(f"colors have shape {colors.shape}, expected ({n}, 3)")
        if colors.dtype != np.uint8:
            colors = np.clip(np.rint(colors), 0, 255).astype(np.uint8)
        for i, channel in enumerate(("red", "green", "blue")):
            fields.append((channel, "u1", "uchar", colors[:, i]))
    taken = {f[0] for f in fields} | {"nx", "ny", "nz", "red", "green", "blue", "alpha"}
    for name, values in (scalars or {}).items():
        values = np.asarray(values)
        if not _PLY_NAME.match(name):
            raise HnfUsageError(
                f"scalar name {name!r} is not a valid PLY property name; use letters, digits and underscores"
            )
        if name in taken:
            raise HnfUsageError(f"scalar name {name!r} clashes with a standard PLY property")
        if values.shape != (n,):
            raise HnfUsageError(f"scalar {name!r} has shape {values.shape}, expected ({n},)")
        taken.add(name)
        fields.append((name, ftype, fname, values))

    record = np.empty(n, dtype=[(name, dt) for name, dt, _, _ in fields])
    for name, _, _, values in fields:
        record[name] = values
    lines = ["ply", "format binary_little_endian 1.0", "comment written by hnf"]
    for key, value in (comments or {}).items():
        text = json.dumps(to_jsonable(value), separators=(",", ":"))
        lines.append(f"comment {key}={text}".replace("\n", " ").replace("\r", " "))
    lines.append(f"element vertex {n}")
    lines.extend(f"property {ptype} {name}" for name, _, ptype, _ in fields)
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii", errors="replace")
    with atomic_output(path, force=force) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(record.tobytes())
    return Path(path)


def write_npy(path: str | Path, array: np.ndarray, *, force: bool = False) -> Path:
    """Write one array to a ``.npy`` file, atomically.

    Parameters
    ----------
    path : str or Path
        Destination ``.npy`` file.
    array : np.ndarray
        Any numeric array.
    force : bool, default False
        Overwrite an existing file.

    Returns
    -------
    Path
        The written path.
    """
    arr = np.asarray(array)
    with atomic_output(path, force=force) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, arr, allow_pickle=False)
    return Path(path)


def write_text_table(
    stream: TextIO,
    columns: Mapping[str, np.ndarray],
    *,
    delimiter: str = " ",
    comment_header: bool = True,
    float_format: str = "%.9g",
) -> None:
    """Write columns as a text table with one header line.

    Parameters
    ----------
    stream : text stream
        Where to write (e.g. ``sys.stdout`` for ``-o -``).
    columns : mapping of str to np.ndarray of shape (N,)
        Column names and values, all the same length. Integer and boolean
        columns are written as integers, others with ``float_format``.
    delimiter : str, default " "
        Column separator.
    comment_header : bool, default True
        Start the header with ``# `` (readable by :func:`hnf_cli.io.points.read_points`
        and by ``numpy.loadtxt``); ``False`` writes a plain CSV header.
    float_format : str, default "%.9g"
        printf-style format of float columns (9 significant digits keep float32 exact).
    """
    names = list(columns)
    arrays = [np.asarray(columns[k]) for k in names]
    if not arrays:
        raise HnfUsageError("nothing to write: the table has no columns")
    n = arrays[0].shape[0] if arrays[0].ndim else 1
    for name, arr in zip(names, arrays, strict=True):
        if arr.shape != (n,):
            raise HnfUsageError(f"column {name!r} has shape {arr.shape}, expected ({n},)")
    header = delimiter.join(names)
    stream.write(("# " + header if comment_header else header) + "\n")
    formats = ["%d" if a.dtype.kind in "iub" else float_format for a in arrays]
    row_format = delimiter.join(formats) + "\n"
    converted = [a.astype(np.int64) if a.dtype.kind in "iub" else a.astype(np.float64) for a in arrays]
    chunk = 65536
    for start in range(0, n, chunk):
        block = [c[start : start + chunk].tolist() for c in converted]
        stream.write("".join(row_format % row for row in zip(*block, strict=True)))


def write_json_report(path: str | Path, report: Mapping[str, Any], *, force: bool = False) -> Path | None:
    """Write a report as pretty JSON, atomically (or to stdout when ``path`` is ``"-"``).

    numpy scalars and arrays become numbers and lists, paths become strings,
    and NaN / infinite floats become ``null`` (JSON has no such numbers).

    Parameters
    ----------
    path : str or Path
        Destination ``.json`` file, or ``"-"`` for standard output.
    report : mapping
        The report.
    force : bool, default False
        Overwrite an existing file.

    Returns
    -------
    Path or None
        The written path (``None`` for stdout).
    """
    text = json.dumps(to_jsonable(report), indent=2, sort_keys=False, allow_nan=False) + "\n"
    if str(path) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
        return None
    with atomic_output(path, force=force) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def write_output(
    path: str | Path,
    *,
    points: np.ndarray,
    values: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any] | None = None,
    force: bool = False,
    color_by: str | None = "auto",
) -> Path | None:
    """Write query points and computed values, choosing the format by extension.

    Parameters
    ----------
    path : str or Path
        Destination; its extension picks the format: ``.h5`` / ``.hdf5``
        (dataset ``points`` plus one per value, ``attrs`` as attributes),
        ``.ply`` (normals as ``nx ny nz``, other per-point arrays as float
        properties, colours by a scalar), ``.npy`` (the primary value: the
        first entry of ``values``, or the points when ``values`` is empty),
        ``.csv`` (comma-separated), ``.xyz`` / ``.txt`` or ``"-"`` for stdout
        (space-separated, ``#`` header).
    points : np.ndarray, shape (N, m)
        Query points, in the frame the user gave them.
    values : mapping of str to np.ndarray of shape (N,) or (N, k)
        Computed values, e.g. ``{"normals": (N, 3), "sdf": (N,)}``; the first
        entry is the primary one.
    attrs : mapping, optional
        Metadata (HDF5 attributes, PLY comments; ignored by the other formats).
    force : bool, default False
        Overwrite an existing file.
    color_by : str or None, default "auto"
        PLY only: the scalar to colour points by; ``"auto"`` uses the first
        1D value when matplotlib is installed, ``None`` writes no colours.

    Returns
    -------
    Path or None
        The written path (``None`` for stdout).

    Raises
    ------
    HnfUsageError
        Unknown extension, an existing file without ``force``, or arrays
        whose lengths do not match the points.
    """
    points = np.asarray(points)
    if points.ndim != 2:
        raise HnfUsageError(f"points must have shape (N, m), got {points.shape}")
    n = points.shape[0]
    values = {k: np.asarray(v) for k, v in values.items()}
    for name, arr in values.items():
        if arr.ndim not in (1, 2) or arr.shape[0] != n:
            raise HnfUsageError(
                f"value {name!r} has shape {arr.shape}, expected ({n},) or ({n}, k) to match the points"
            )
    if str(path) == "-":
        write_text_table(sys.stdout, flatten_columns(points, values))
        sys.stdout.flush()
        return None
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in OUTPUT_EXTENSIONS:
        raise HnfUsageError(
            f"cannot write {path}: unknown extension {suffix or '(none)'!r}; supported: "
            f"{', '.join(OUTPUT_EXTENSIONS)} or '-' for stdout"
        )
    if suffix in (".h5", ".hdf5"):
        return write_hdf5(path, {"points": points, **values}, attrs, force=force)
    if suffix == ".npy":
        primary = next(iter(values.values())) if values else points
        return write_npy(path, primary, force=force)
    if suffix == ".ply":
        return _write_ply_output(path, points, values, attrs, force, color_by)
    comma = suffix == ".csv"
    with atomic_output(path, force=force) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            write_text_table(
                f,
                flatten_columns(points, values),
                delimiter="," if comma else " ",
                comment_header=not comma,
            )
    return path


def _write_ply_output(
    path: Path,
    points: np.ndarray,
    values: Mapping[str, np.ndarray],
    attrs: Mapping[str, Any] | None,
    force: bool,
    color_by: str | None,
) -> Path:
    if points.shape[1] != 3:
        raise HnfUsageError(f"PLY output needs 3D points, got {points.shape[1]} coordinates; use .h5, .npy or .csv")
    normals = values.get("normals")
    if normals is not None and normals.shape != (points.shape[0], 3):
        normals = None
    rest = {k: v for k, v in values.items() if not (k == "normals" and normals is not None)}
    scalars = {k: v for k, v in flatten_columns(np.zeros((points.shape[0], 0)), rest).items()}
    colors = None
    if color_by == "auto":
        first = next((k for k, v in rest.items() if v.ndim == 1), None)
        if first is not None and have_matplotlib():
            colors = colormap(rest[first])
    elif color_by is not None:
        if color_by not in rest or rest[color_by].ndim != 1:
            choices = ", ".join(k for k, v in rest.items() if v.ndim == 1) or "none"
            raise HnfUsageError(f"cannot colour by {color_by!r}; per-point scalars: {choices}")
        colors = colormap(rest[color_by])
    return write_ply_points(path, points, normals=normals, scalars=scalars, colors=colors, comments=attrs, force=force)

