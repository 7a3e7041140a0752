"""Outputs written block by block: HDF5 (resizable datasets), Zarr (directory store), ``.npy``.

:func:`stream_output` opens a :class:`StreamWriter` on a temporary file (or folder) beside
the destination; blocks of rows are appended in order with ``write(start, columns)`` and
the file replaces the destination only when the block ends without error, as
:func:`~hnf_cli.io.atomic.atomic_output` does for whole files. Memory holds one block.

Layouts (the same datasets and attributes as :func:`~hnf_cli.io.outputs.write_output`):

- ``.h5`` / ``.hdf5``: one dataset per column (``points`` first), gzip level 4, chunked
  along rows and resized as blocks arrive; ``attrs`` as file attributes.
- ``.zarr``: a Zarr group with one array per column, ``attrs`` as group attributes.
- ``.npy``: the primary column only (the first value after ``points``).

:func:`merge_outputs` joins shard files (``--shard I/N``) into one.

Example
-------
>>> import numpy as np, tempfile, pathlib
>>> from hnf_cli.io.stream_outputs import stream_output
>>> out = pathlib.Path(tempfile.mkdtemp()) / "out.npy"
>>> with stream_output(out, 4, attrs={}) as w:
...     w.write(0, {"points": np.zeros((2, 3)), "sdf": np.array([1.0, 2.0])})
...     w.write(2, {"points": np.zeros((2, 3)), "sdf": np.array([3.0, 4.0])})
>>> np.load(out).tolist()
[1.0, 2.0, 3.0, 4.0]
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from hnf_cli.errors import HnfError, HnfUsageError
from hnf_cli.io.atomic import atomic_output, check_output_path
from hnf_cli.io.encode import hdf5_attr

__all__ = ["SHARD_ATTRS", "STREAM_OUTPUT_EXTENSIONS", "StreamWriter", "merge_outputs", "read_output",
           "stream_output"]

STREAM_OUTPUT_EXTENSIONS: tuple[str, ...] = (".h5", ".hdf5", ".zarr", ".npy")
SHARD_ATTRS: tuple[str, ...] = ("shard", "first_index", "total_points")
"""Attributes a ``--shard`` output carries (and :func:`merge_outputs` removes)."""

CHUNK_BYTES = 2**18
"""Target size of one stored chunk (HDF5 / Zarr), in bytes."""
HDF5_CACHE_BYTES = 2**22
"""HDF5 chunk cache of a streamed file, per dataset (it fills up to this size over a long run):
partly written chunks stay in it (with h5py's 1 MiB default each small block rewrote, i.e.
decompressed and recompressed, a whole chunk)."""


def _chunk_rows(tail: tuple[int, ...]) -> int:
    return max(1, CHUNK_BYTES // (8 * max(1, int(np.prod(tail, dtype=np.int64)))))


class StreamWriter:
    """Appends blocks of rows to a temporary output; see :func:`stream_output`."""

    def __init__(self, tmp: Path, suffix: str, n: int, attrs: Mapping[str, Any]) -> None:
        self.tmp, self.suffix, self.n, self.attrs = tmp, suffix, int(n), dict(attrs)
        self.rows = 0
        self._h5: Any = None
        self._zarr: Any = None
        self._npy: Any = None
        self._columns: dict[str, tuple[tuple[int, ...], np.dtype]] | None = None

    def write(self, start: int, columns: Mapping[str, np.ndarray]) -> None:
        """Append rows ``start .. start + len - 1``; blocks must come in order, same columns each time."""
        if start != self.rows:
            raise HnfError(f"internal error: block at row {start} written after {self.rows} rows")
        cols = {k: np.asarray(v) for k, v in columns.items()}
        length = len(next(iter(cols.values())))
        if any(len(v) != length for v in cols.values()) or start + length > self.n:
            raise HnfError(f"internal error: block of rows {start}..{start + length} does not fit {self.n} rows")
        shapes = {k: (v.shape[1:], v.dtype) for k, v in cols.items()}
        if self._columns is None:
            self._columns = shapes
            self._open(cols)
        elif shapes != self._columns:
            raise HnfError("internal error: a block's columns differ from the first block's")
        stop = start + length
        if self._h5 is not None:
            for name, values in cols.items():
                self._h5[name].resize(stop, axis=0)
                self._h5[name][start:stop] = values
        elif self._zarr is not None:
            for name, values in cols.items():
                self._zarr[name][start:stop] = values
        else:
            primary = self._primary(cols)
            self._npy.write(np.ascontiguousarray(primary, dtype=primary.dtype).tobytes())
        self.rows = stop

    @staticmethod
    def _primary(cols: Mapping[str, np.ndarray]) -> np.ndarray:
        rest = [v for k, v in cols.items() if k != "points"]
        return rest[0] if rest else cols["points"]

    def _open(self, cols: Mapping[str, np.ndarray]) -> None:
        if self.suffix in (".h5", ".hdf5"):
            import h5py

            self._h5 = h5py.File(self.tmp, "w", rdcc_nbytes=HDF5_CACHE_BYTES)
            for name, values in cols.items():
                tail = values.shape[1:]
                self._h5.create_dataset(name, shape=(0, *tail), maxshape=(None, *tail), dtype=values.dtype,
                                        chunks=(_chunk_rows(tail), *tail), compression="gzip",
                                        compression_opts=4, track_times=False)
            for key, value in self.attrs.items():
                self._h5.attrs[key] = hdf5_attr(key, value)
        elif self.suffix == ".zarr":
            import zarr

            self._zarr = zarr.open_group(store=str(self.tmp), mode="w")
            for name, values in cols.items():
                tail = values.shape[1:]
                self._zarr.create_array(name, shape=(self.n, *tail), chunks=(_chunk_rows(tail), *tail),
                                        dtype=values.dtype)
            self._zarr.attrs.update({k: _jsonable(v) for k, v in self.attrs.items()})
        else:
            primary = self._primary(cols)
            self._npy = open(self.tmp, "wb")  # noqa: SIM115 - closed by close()
            header = {"descr": np.lib.format.dtype_to_descr(primary.dtype), "fortran_order": False,
                      "shape": (self.n, *primary.shape[1:])}
            np.lib.format.write_array_header_1_0(self._npy, header)

    def close(self) -> None:
        """Close the temporary output (the rename is :func:`stream_output`'s)."""
        if self._h5 is not None:
            self._h5.close()
        if self._npy is not None:
            self._npy.close()
        self._h5 = self._npy = None


def _jsonable(value: Any) -> Any:
    from hnf_cli.io.encode import to_jsonable

    return to_jsonable(value)


@contextlib.contextmanager
def stream_output(path: str | Path, n: int, *, attrs: Mapping[str, Any], force: bool = False
                  ) -> Iterator[StreamWriter]:
    """A :class:`StreamWriter` for ``n`` rows whose file replaces ``path`` when the block ends.

    ``path``'s extension picks the layout (:data:`STREAM_OUTPUT_EXTENSIONS`); nothing is
    overwritten without ``force``; on any error the temporary output is removed. All ``n``
    rows must have been written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in STREAM_OUTPUT_EXTENSIONS:
        raise HnfUsageError(f"cannot stream to {path}: use one of {', '.join(STREAM_OUTPUT_EXTENSIONS)}")
    if suffix == ".zarr":
        with _atomic_folder(path, force=force) as tmp:
            writer = StreamWriter(tmp, suffix, n, attrs)
            yield writer
            _check_complete(writer, path)
        return
    with atomic_output(path, force=force) as tmp:
        writer = StreamWriter(tmp, suffix, n, attrs)
        try:
            yield writer
        finally:
            writer.close()
        _check_complete(writer, path)


def _check_complete(writer: StreamWriter, path: Path) -> None:
    if writer.rows != writer.n:
        raise HnfError(f"internal error: {writer.rows} of {writer.n} rows written to {path}")


@contextlib.contextmanager
def _atomic_folder(path: Path, *, force: bool) -> Iterator[Path]:
    """:func:`atomic_output` for a folder output (a Zarr store): build beside it, then rename."""
    if path.exists() and not force:
        raise HnfUsageError(f"output {path} exists; pass --force to overwrite")
    if path.exists() and not path.is_dir():
        raise HnfUsageError(f"output {path} exists and is not a Zarr store (a folder); remove it first")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise HnfError(f"output folder {parent} does not exist; create it first")
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}{path.suffix}")
    try:
        yield tmp
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}-{secrets.token_hex(4)}")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --------------------------------------------------------------------------- reading back, merging


def read_output(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Open an HDF5 or Zarr output: (column name -> lazily sliceable array, attributes).

    HDF5 arrays stay valid while the file is open; the caller closes it via
    ``attrs["__close__"]()`` (a no-op for Zarr).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.exists():
        raise HnfError(f"shard {path} does not exist; check the path")
    try:
        if suffix in (".h5", ".hdf5"):
            import h5py

            f = h5py.File(path, "r")
            cols = _ordered({name: f[name] for name in f if isinstance(f[name], h5py.Dataset)})
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
            return cols, {**attrs, "__close__": f.close}
        if suffix == ".zarr":
            import zarr

            g = zarr.open_group(store=str(path), mode="r")
            cols = _ordered(dict(g.arrays()))
            return cols, {**dict(g.attrs), "__close__": lambda: None}
    except HnfError:
        raise
    except Exception as exc:  # h5py / zarr raise many kinds on bad files
        raise HnfError(f"cannot read shard {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
                       ) from exc
    raise HnfUsageError(f"cannot merge {path}: shards must be .h5, .hdf5 or .zarr outputs of --shard")


def _ordered(cols: dict[str, Any]) -> dict[str, Any]:
    """Columns in the order the query jobs write them (stores list them by name): points, the
    curvature value, normals, sdf, then any other."""
    from hnf_cli.point_queries import QUANTITY_DATASET

    rank = {"points": 0, **{name: 1 for name in QUANTITY_DATASET.values()}, "normals": 2, "sdf": 3}
    return dict(sorted(cols.items(), key=lambda item: (rank.get(item[0], 4), item[0])))


def merge_outputs(shards: list[str | Path], output: str | Path, *, force: bool = False, block: int = 2**16
                  ) -> dict[str, Any]:
    """Join the outputs of ``--shard I/N`` runs into one file, in query order.

    The shards (any order) must carry the :data:`SHARD_ATTRS`, agree on every other
    attribute and column, and cover the ``total_points`` queries exactly once; the result
    has the attributes and datasets of the unsharded run. Returns a summary dict.
    """
    if not shards:
        raise HnfUsageError("give the shard files to merge")
    if Path(output).suffix.lower() != ".zarr":
        check_output_path(output, force)  # a Zarr store is checked when it is opened
    opened = []
    try:
        for path in shards:
            cols, attrs = read_output(path)
            opened.append((Path(path), cols, attrs))
            missing = [a for a in SHARD_ATTRS if a not in attrs]
            if missing:
                raise HnfError(f"{path} is not a shard output (no {', '.join(missing)} attribute); merge the "
                               "outputs of `--shard I/N` runs")
        opened.sort(key=lambda item: int(item[2]["first_index"]))
        base = {k: v for k, v in opened[0][2].items() if k not in SHARD_ATTRS and k != "__close__"}
        total = int(opened[0][2]["total_points"])
        names = list(opened[0][1])
        expect = 0
        for path, cols, attrs in opened:
            other = {k: v for k, v in attrs.items() if k not in SHARD_ATTRS and k != "__close__"}
            if _attr_key(other) != _attr_key(base) or int(attrs["total_points"]) != total:
                raise HnfError(f"{path} comes from another run than {opened[0][0]} (settings, checkpoint or point "
                               "count differ); merge shards of one run")
            if list(cols) != names:
                raise HnfError(f"{path} has columns {list(cols)}, {opened[0][0]} has {names}")
            first = int(attrs["first_index"])
            if first != expect:
                gap = "overlaps the previous shard" if first < expect else f"leaves rows {expect}..{first - 1} out"
                raise HnfError(f"{path} starts at query {first}: it {gap}; pass every shard of the run once")
            expect = first + int(cols["points"].shape[0])
        if expect != total:
            raise HnfError(f"the shards cover queries 0..{expect - 1} of {total}; shards are missing")
        with stream_output(output, total, attrs=base, force=force) as writer:
            for _, cols, _ in opened:
                rows = int(cols["points"].shape[0])
                for lo in range(0, rows, block):
                    hi = min(lo + block, rows)
                    writer.write(writer.rows, {name: np.asarray(cols[name][lo:hi]) for name in names})
    finally:
        for _, _, attrs in opened:
            attrs["__close__"]()
    return {"output": str(output), "shards": len(opened), "points": total, "columns": names}


def _attr_key(attrs: Mapping[str, Any]) -> str:
    import json

    return json.dumps({k: _jsonable(v.tolist() if hasattr(v, "tolist") else v) for k, v in sorted(attrs.items())},
                      sort_keys=True, default=str)
