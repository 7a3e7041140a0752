"""Query points read block by block: HDF5, Zarr and ``.npy`` files are never loaded whole.

:func:`open_points` returns a :class:`PointSource` whose ``read(start, stop)`` gives rows
``start .. stop - 1`` as a checked ``(stop - start, dim)`` float64 array, so a job over
10^9 points holds one block at a time:

- ``.h5`` / ``.hdf5``: the dataset ``points`` (or the only 2D dataset), sliced by h5py;
- ``.zarr``: a Zarr directory store holding a 2D array (or a group with array ``points``);
- ``.npy``: read at file offsets (the header, then ``count`` rows per block). The rows
  are read, not memory-mapped, on purpose: touched pages of a memory map stay resident
  and count in the process's RSS, which would again grow with N.

Every other input (PLY/OBJ/OFF/STL, text tables, stdin) is read whole by
:func:`~hnf_cli.io.points.read_points` and then served block by block.

Example
-------
>>> import numpy as np, tempfile, pathlib
>>> from hnf_cli.io.point_stream import open_points
>>> path = pathlib.Path(tempfile.mkdtemp()) / "pts.npy"
>>> np.save(path, np.arange(12.0).reshape(4, 3))
>>> with open_points(path) as src:
...     src.n, src.read(1, 3).tolist()
(4, [[3.0, 4.0, 5.0], [6.0, 7.0, 8.0]])
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfError, HnfFileNotFoundError
from hnf_cli.io.limits import check_regular_file
from hnf_cli.io.points import HDF5_EXTENSIONS, NPY_EXTENSIONS, NUMERIC_KINDS, hdf5_dataset, npy_header, read_points

__all__ = ["STREAMED_EXTENSIONS", "ZARR_EXTENSIONS", "PointSource", "is_streamed", "open_points", "read_zarr"]

ZARR_EXTENSIONS: tuple[str, ...] = (".zarr",)
STREAMED_EXTENSIONS: tuple[str, ...] = HDF5_EXTENSIONS + ZARR_EXTENSIONS + NPY_EXTENSIONS
"""Point files read block by block (all others are read whole)."""


def is_streamed(path: str | Path | None) -> bool:
    """Whether :func:`open_points` reads ``path`` block by block (HDF5, Zarr, ``.npy``)."""
    return path is not None and str(path) != "-" and Path(path).suffix.lower() in STREAMED_EXTENSIONS


class PointSource:
    """Rows of an ``(n, dim)`` point set, read on demand.

    Attributes
    ----------
    n, dim
        Number of points and coordinates per point.
    origin
        Where the points come from (``"file PATH"``), for reports.
    streamed
        True when blocks are read from the file as asked (not held in memory).
    """

    def __init__(self, n: int, dim: int, origin: str, streamed: bool, source: str) -> None:
        self.n, self.dim, self.origin, self.streamed, self.source = int(n), int(dim), origin, streamed, source

    def _rows(self, start: int, stop: int) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError

    def read(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start .. stop - 1``, ``(stop - start, dim)`` float64, finite (else :class:`HnfError`)."""
        if not 0 <= start <= stop <= self.n:
            raise ValueError(f"rows {start}..{stop} outside 0..{self.n}")
        rows = _as_float(self._rows(start, stop), self.source)
        bad = ~np.isfinite(rows).all(axis=1)
        if bad.any():
            first = start + int(np.flatnonzero(bad)[0])
            raise HnfError(f"{self.source}: row {first} (and {int(bad.sum()) - 1} more in rows {start}..{stop - 1}) "
                           "holds NaN or infinite values; remove or fix them")
        return np.ascontiguousarray(rows, dtype=np.float64)

    def close(self) -> None:
        """Release the file (a no-op for sources held in memory)."""

    def __enter__(self) -> PointSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ArraySource(PointSource):
    """Points held in memory (text / mesh inputs, the zero level set)."""

    def __init__(self, points: np.ndarray, origin: str) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        super().__init__(len(self.points), self.points.shape[1], origin, False, origin)

    def _rows(self, start: int, stop: int) -> np.ndarray:
        return self.points[start:stop]


class _NpySource(PointSource):
    def __init__(self, path: Path, dim: int) -> None:
        # dtype (float / integer only) and declared size against the file, from the header alone
        shape, fortran, dtype, self.offset = npy_header(path, f"points file {path}")
        _check_shape(path, tuple(shape), dim)
        if fortran:
            raise HnfError(f"{path}: a Fortran-ordered .npy cannot be streamed; save it with "
                           "numpy.save(path, numpy.ascontiguousarray(points))")
        self.path, self.dtype = path, dtype
        need = self.offset + math.prod(shape) * dtype.itemsize
        if path.stat().st_size < need:
            raise HnfError(f"{path} is truncated: its header's declared shape {tuple(shape)} needs {need} bytes, the "
                           f"file has {path.stat().st_size}")
        super().__init__(shape[0], dim, f"file {path}", True, str(path))

    def _rows(self, start: int, stop: int) -> np.ndarray:
        with open(self.path, "rb") as handle:
            handle.seek(self.offset + start * self.dim * self.dtype.itemsize)
            flat = np.fromfile(handle, dtype=self.dtype, count=(stop - start) * self.dim)
        return flat.reshape(stop - start, self.dim)


class _Hdf5Source(PointSource):
    def __init__(self, path: Path, dim: int) -> None:
        import h5py

        try:
            self.file = h5py.File(path, "r")
        except Exception as exc:  # h5py raises OSError and others on bad files
            raise HnfError(f"cannot read points from {path}: {_reason(exc)}") from exc
        try:
            self.dataset = _hdf5_points(self.file, path)
            _check_shape(path, self.dataset.shape, dim)
        except BaseException:
            self.file.close()
            raise
        super().__init__(self.dataset.shape[0], dim, f"file {path}", True, str(path))

    def _rows(self, start: int, stop: int) -> np.ndarray:
        return self.dataset[start:stop]

    def close(self) -> None:
        self.file.close()


class _ZarrSource(PointSource):
    def __init__(self, path: Path, dim: int) -> None:
        self.array = _zarr_points(path)
        _check_shape(path, tuple(self.array.shape), dim)
        super().__init__(self.array.shape[0], dim, f"file {path}", True, str(path))

    def _rows(self, start: int, stop: int) -> np.ndarray:
        return np.asarray(self.array[start:stop])


def open_points(path: str | Path, *, dim: int = 3) -> PointSource:
    """A :class:`PointSource` over a points file (``"-"``: a text table on stdin).

    HDF5, Zarr and ``.npy`` files are read block by block; other formats are read whole
    by :func:`~hnf_cli.io.points.read_points`, with its checks and errors.
    """
    if not is_streamed(path):
        return ArraySource(read_points(path, dim=dim), f"file {path}")
    path = Path(path)
    if not path.exists():
        raise HnfFileNotFoundError(f"points file {path} does not exist; check the path")
    suffix = path.suffix.lower()
    if suffix in ZARR_EXTENSIONS:
        return _ZarrSource(path, dim)
    if path.is_dir():
        raise HnfError(f"points path {path} is a folder; pass a points file")
    check_regular_file(path, "points file")  # a device or FIFO is refused unopened
    if suffix in NPY_EXTENSIONS:
        return _NpySource(path, dim)
    return _Hdf5Source(path, dim)


def declared_rows(path: str | Path) -> int | None:
    """Rows a streamed points file declares, from its header alone (None: not a streamed
    file, or unreadable: the readers then report what is wrong)."""
    if not is_streamed(path):
        return None
    try:
        if Path(path).suffix.lower() not in ZARR_EXTENSIONS:
            check_regular_file(path, "points file")  # _declared_dim opens it: a FIFO would block
        with open_points(path, dim=_declared_dim(Path(path))) as src:
            return src.n
    except Exception:  # noqa: BLE001 - any problem is reported by the reader proper
        return None


def _declared_dim(path: Path) -> int:
    suffix = path.suffix.lower()
    if suffix in NPY_EXTENSIONS:
        shape = npy_header(path, f"points file {path}")[0]
    elif suffix in ZARR_EXTENSIONS:
        shape = tuple(_zarr_points(path).shape)
    else:
        import h5py

        with h5py.File(path, "r") as f:
            shape = _hdf5_points(f, path).shape
    return int(shape[1]) if len(shape) == 2 else -1


def read_zarr(path: str | Path, *, dim: int = 3) -> np.ndarray:
    """All points of a Zarr store, ``(N, dim)`` float64 (for commands that need them whole)."""
    from hnf_cli.io.limits import check_allocation, memory_budget_bytes

    with open_points(path, dim=dim) as src:
        check_allocation(f"points file {path} (declared shape ({src.n}, {src.dim}))", 8 * src.n * src.dim,
                         memory_budget_bytes(), "stream it instead (hnf normals/curvature into a .h5/.zarr/.npy "
                         "output), or raise the budget with HNF_MAX_MEMORY_MB")
        return src.read(0, src.n)


# --------------------------------------------------------------------------- helpers


def _check_shape(path: Path, shape: tuple[int, ...], dim: int) -> None:
    if len(shape) != 2 or shape[1] != dim:
        raise HnfError(f"{path}: points have shape {shape}, expected (N, {dim}) with one row per point and "
                       f"{dim} coordinates")
    if shape[0] == 0:
        raise HnfError(f"{path} holds no points (zero rows); pass a non-empty file")


def _hdf5_points(f: Any, path: Path) -> Any:
    """The points dataset of an open HDF5 file (``points``, else its only 2D dataset), checked by
    :func:`~hnf_cli.io.points.hdf5_dataset` (a hard link to numeric data stored in the file)."""
    import h5py

    dataset = hdf5_dataset(f, "points", f"points file {path}")
    if dataset is not None:
        return dataset
    found: list[str] = []
    f.visititems(lambda name, obj: found.append(name) if isinstance(obj, h5py.Dataset) and obj.ndim == 2 else None)
    if len(found) != 1:
        listing = ", ".join(f"{n} {f[n].shape}" for n in found) or "none"
        raise HnfError(f"{path}: no dataset named 'points' and {len(found)} 2D datasets ({listing}); store the "
                       "points as dataset 'points'")
    return hdf5_dataset(f, found[0], f"points file {path}")


def _zarr_points(path: Path) -> Any:
    try:
        import zarr
    except ImportError as exc:  # pragma: no cover - zarr is a dependency
        raise HnfError("reading .zarr stores needs zarr; pip install zarr") from exc
    if not path.is_dir():
        raise HnfError(f"{path} is not a Zarr directory store (a folder); write it with zarr.open_array")
    try:
        node = zarr.open(store=str(path), mode="r")
    except Exception as exc:  # zarr raises many kinds on bad stores
        raise HnfError(f"cannot read points from {path}: {_reason(exc)}") from exc
    if isinstance(node, zarr.Array):
        return node
    if "points" in node and isinstance(node["points"], zarr.Array):
        return node["points"]
    raise HnfError(f"{path}: a Zarr group without an array 'points'; store the points as array 'points'")


def _as_float(arr: np.ndarray, source: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.names is not None or arr.dtype.kind not in NUMERIC_KINDS:
        raise HnfError(f"{source}: points must be numbers, found dtype {arr.dtype}")
    return arr.astype(np.float64, copy=False)


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__

